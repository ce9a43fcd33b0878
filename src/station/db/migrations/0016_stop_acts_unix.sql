-- Who reset and who recovered a stop, as the kernel names the process that asked: the Unix login
-- beside the station user (the service's socket peer, or the user running the window).
ALTER TABLE stops ADD COLUMN reset_unix TEXT;
ALTER TABLE stops ADD COLUMN recovered_unix TEXT;

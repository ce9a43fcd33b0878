-- Version 11: real cameras. Each face keeps the frame it was measured on (the driver's sequence
-- number, the start of its exposure after the stage's READY, the buffers discarded before it as
-- exposed before the stop) and its edge width; each run keeps its cameras' proven settings.
ALTER TABLE faces ADD COLUMN frame_sequence INTEGER;
ALTER TABLE faces ADD COLUMN exposed_after_ready_ms REAL;
ALTER TABLE faces ADD COLUMN stale_discarded INTEGER;
ALTER TABLE faces ADD COLUMN edge_sigma_px REAL;
CREATE TABLE run_cameras (
    run_id INTEGER NOT NULL REFERENCES runs(id),
    camera INTEGER NOT NULL,
    settings_hash TEXT NOT NULL,     -- 12 hex digits over the mode and the configured controls
    settings TEXT NOT NULL,          -- JSON: identity, backend, mode, streaming, every control
    PRIMARY KEY (run_id, camera)
);

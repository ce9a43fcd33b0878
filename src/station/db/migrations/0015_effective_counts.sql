-- Version 15: one count. The counts per run that the Live screen, run summaries and History read
-- count each cube once, by its effective verdict (a lead's accept or reject, or a second look,
-- where there is one; else its classification): a reinspect cube a lead decided no longer waits in
-- "reinspect", and a cube whose second look stands for it is not counted beside that second look.
DROP TRIGGER run_counts_insert;
DROP TRIGGER run_counts_update;
DROP TRIGGER run_counts_delete;
DELETE FROM run_counts;
INSERT INTO run_counts
  SELECT run_id, state, COALESCE(effective_verdict, verdict, ''), COALESCE(destination, ''), COUNT(*)
  FROM cubes WHERE superseded_by IS NULL
  GROUP BY run_id, state, COALESCE(effective_verdict, verdict, ''), COALESCE(destination, '');
CREATE TRIGGER run_counts_insert AFTER INSERT ON cubes WHEN NEW.superseded_by IS NULL BEGIN
  INSERT INTO run_counts VALUES (NEW.run_id, NEW.state, COALESCE(NEW.effective_verdict, NEW.verdict, ''),
      COALESCE(NEW.destination, ''), 1)
    ON CONFLICT (run_id, state, verdict, destination) DO UPDATE SET n = n + 1;
END;
CREATE TRIGGER run_counts_update
AFTER UPDATE OF run_id, state, verdict, effective_verdict, destination, superseded_by ON cubes BEGIN
  UPDATE run_counts SET n = n - 1 WHERE OLD.superseded_by IS NULL AND run_id = OLD.run_id AND state = OLD.state
    AND verdict = COALESCE(OLD.effective_verdict, OLD.verdict, '') AND destination = COALESCE(OLD.destination, '');
  INSERT INTO run_counts
    SELECT NEW.run_id, NEW.state, COALESCE(NEW.effective_verdict, NEW.verdict, ''), COALESCE(NEW.destination, ''), 1
    WHERE NEW.superseded_by IS NULL
    ON CONFLICT (run_id, state, verdict, destination) DO UPDATE SET n = n + 1;
END;
CREATE TRIGGER run_counts_delete AFTER DELETE ON cubes WHEN OLD.superseded_by IS NULL BEGIN
  UPDATE run_counts SET n = n - 1 WHERE run_id = OLD.run_id AND state = OLD.state
    AND verdict = COALESCE(OLD.effective_verdict, OLD.verdict, '') AND destination = COALESCE(OLD.destination, '');
END;

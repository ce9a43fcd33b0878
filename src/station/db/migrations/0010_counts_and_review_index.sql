-- Version 10: a year of data. The counts per run are kept incrementally (the Live screen reads them
-- after every cube, History for every run), and the reinspection queue has an index of its own.
CREATE TABLE run_counts (
    run_id INTEGER NOT NULL,
    state TEXT NOT NULL,
    verdict TEXT NOT NULL,           -- '' for none
    destination TEXT NOT NULL,       -- '' for none
    n INTEGER NOT NULL,
    PRIMARY KEY (run_id, state, verdict, destination)
) WITHOUT ROWID;
INSERT INTO run_counts
  SELECT run_id, state, COALESCE(verdict, ''), COALESCE(destination, ''), COUNT(*)
  FROM cubes GROUP BY run_id, state, COALESCE(verdict, ''), COALESCE(destination, '');
CREATE TRIGGER run_counts_insert AFTER INSERT ON cubes BEGIN
  INSERT INTO run_counts VALUES (NEW.run_id, NEW.state, COALESCE(NEW.verdict, ''), COALESCE(NEW.destination, ''), 1)
    ON CONFLICT (run_id, state, verdict, destination) DO UPDATE SET n = n + 1;
END;
CREATE TRIGGER run_counts_update AFTER UPDATE OF run_id, state, verdict, destination ON cubes BEGIN
  UPDATE run_counts SET n = n - 1 WHERE run_id = OLD.run_id AND state = OLD.state
    AND verdict = COALESCE(OLD.verdict, '') AND destination = COALESCE(OLD.destination, '');
  INSERT INTO run_counts VALUES (NEW.run_id, NEW.state, COALESCE(NEW.verdict, ''), COALESCE(NEW.destination, ''), 1)
    ON CONFLICT (run_id, state, verdict, destination) DO UPDATE SET n = n + 1;
END;
CREATE TRIGGER run_counts_delete AFTER DELETE ON cubes BEGIN
  UPDATE run_counts SET n = n - 1 WHERE run_id = OLD.run_id AND state = OLD.state
    AND verdict = COALESCE(OLD.verdict, '') AND destination = COALESCE(OLD.destination, '');
END;
-- The reinspection queue: flagged cubes and cubes sorted into the reinspection box (the texts of
-- record::CubeState and record::Destination).
CREATE INDEX cubes_review ON cubes(id) WHERE state = 'flagged' OR (state = 'sorted' AND destination = 'reinspect');

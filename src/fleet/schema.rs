//! The central record's schema, version by version: entry `i` takes a record of version `i` to
//! `i + 1` (`fleet init` runs them in order, see `central::migrate`). Each is plain SQL run in a
//! transaction of its own; version 4's cube uids are given after its SQL, in committed batches.

/// The central schema, version by version.
pub(super) const CENTRAL_MIGRATIONS: &[&str] = &[
    "
    CREATE TABLE stations (
        name TEXT PRIMARY KEY,
        last_seen TIMESTAMPTZ NOT NULL DEFAULT now(),
        pending BIGINT NOT NULL DEFAULT 0,
        software TEXT NOT NULL DEFAULT ''
    );
    CREATE TABLE sync_state (station TEXT PRIMARY KEY, last_seq BIGINT NOT NULL);
    CREATE TABLE runs (
        station TEXT NOT NULL, local_id BIGINT NOT NULL,
        started TIMESTAMPTZ NOT NULL, ended TIMESTAMPTZ, status TEXT NOT NULL, mode TEXT NOT NULL,
        software TEXT NOT NULL, owner TEXT, config TEXT NOT NULL,
        PRIMARY KEY (station, local_id)
    );
    CREATE TABLE cubes (
        station TEXT NOT NULL, local_id BIGINT NOT NULL, run_local_id BIGINT NOT NULL,
        label TEXT NOT NULL, seq BIGINT NOT NULL, platform SMALLINT NOT NULL, tag TEXT,
        state TEXT NOT NULL, verdict TEXT, reasons TEXT, category SMALLINT, z_face SMALLINT,
        no_roll BOOLEAN NOT NULL, destination TEXT, destination_reason TEXT, note TEXT,
        loaded TIMESTAMPTZ NOT NULL, classified TIMESTAMPTZ, sorted TIMESTAMPTZ,
        PRIMARY KEY (station, local_id), UNIQUE (station, label)
    );
    CREATE TABLE faces (
        station TEXT NOT NULL, cube_local_id BIGINT NOT NULL, camera SMALLINT NOT NULL,
        face SMALLINT NOT NULL, platform SMALLINT NOT NULL, orientation SMALLINT, status TEXT NOT NULL,
        reason TEXT, x_hole_mm DOUBLE PRECISION, y_hole_mm DOUBLE PRECISION, size_x_mm DOUBLE PRECISION,
        size_y_mm DOUBLE PRECISION, raw_x_hole_mm DOUBLE PRECISION, raw_y_hole_mm DOUBLE PRECISION,
        raw_size_x_mm DOUBLE PRECISION, raw_size_y_mm DOUBLE PRECISION, p_bump DOUBLE PRECISION,
        hole_d_mm DOUBLE PRECISION, tilt_rad DOUBLE PRECISION,
        PRIMARY KEY (station, cube_local_id, camera)
    );
    CREATE TABLE decisions (
        station TEXT NOT NULL, local_id BIGINT NOT NULL, cube_local_id BIGINT NOT NULL,
        utc TIMESTAMPTZ NOT NULL, by_user TEXT NOT NULL, decision TEXT NOT NULL, note TEXT NOT NULL,
        PRIMARY KEY (station, local_id)
    );
    CREATE TABLE events (
        station TEXT NOT NULL, local_id BIGINT NOT NULL, run_local_id BIGINT,
        utc TIMESTAMPTZ NOT NULL, station_ms BIGINT NOT NULL, kind TEXT NOT NULL, text TEXT NOT NULL,
        PRIMARY KEY (station, local_id)
    );
    CREATE TABLE slots (
        station TEXT NOT NULL, category SMALLINT NOT NULL, count INTEGER NOT NULL,
        PRIMARY KEY (station, category)
    );
    CREATE INDEX cubes_category ON cubes (category) WHERE category IS NOT NULL;
",
    "
    -- Cubes per (station, state, verdict, category), kept by statement-level triggers in the
    -- transaction that writes the cubes, so that `fleet status` and `fleet inventory` read a few
    -- hundred rows instead of every cube. No verdict is '' and no category 0 (a key has no NULL).
    -- The trigger function runs as the schema's owner: a station cannot write these counts itself.
    CREATE TABLE cube_counts (
        station TEXT NOT NULL, state TEXT NOT NULL, verdict TEXT NOT NULL, category SMALLINT NOT NULL,
        count BIGINT NOT NULL,
        PRIMARY KEY (station, state, verdict, category)
    );
    CREATE FUNCTION cubeqc_count_cubes() RETURNS trigger LANGUAGE plpgsql SECURITY DEFINER
    SET search_path = pg_catalog, public AS $$
    BEGIN
        IF TG_OP = 'INSERT' THEN
            INSERT INTO cube_counts AS k
            SELECT station, state, coalesce(verdict, ''), coalesce(category, 0), count(*) FROM new_rows
            GROUP BY 1, 2, 3, 4
            ON CONFLICT (station, state, verdict, category) DO UPDATE SET count = k.count + EXCLUDED.count;
        ELSIF TG_OP = 'UPDATE' THEN
            INSERT INTO cube_counts AS k
            SELECT station, state, verdict, category, sum(n) FROM (
                SELECT station, state, coalesce(verdict, '') AS verdict, coalesce(category, 0) AS category, 1 AS n
                FROM new_rows
                UNION ALL
                SELECT station, state, coalesce(verdict, ''), coalesce(category, 0), -1 FROM old_rows
            ) d GROUP BY 1, 2, 3, 4 HAVING sum(n) <> 0
            ON CONFLICT (station, state, verdict, category) DO UPDATE SET count = k.count + EXCLUDED.count;
        ELSE
            INSERT INTO cube_counts AS k
            SELECT station, state, coalesce(verdict, ''), coalesce(category, 0), -count(*) FROM old_rows
            GROUP BY 1, 2, 3, 4
            ON CONFLICT (station, state, verdict, category) DO UPDATE SET count = k.count + EXCLUDED.count;
        END IF;
        RETURN NULL;
    END $$;
    CREATE TRIGGER cubes_counted_insert AFTER INSERT ON cubes REFERENCING NEW TABLE AS new_rows
        FOR EACH STATEMENT EXECUTE FUNCTION cubeqc_count_cubes();
    CREATE TRIGGER cubes_counted_update AFTER UPDATE ON cubes REFERENCING OLD TABLE AS old_rows NEW TABLE AS new_rows
        FOR EACH STATEMENT EXECUTE FUNCTION cubeqc_count_cubes();
    CREATE TRIGGER cubes_counted_delete AFTER DELETE ON cubes REFERENCING OLD TABLE AS old_rows
        FOR EACH STATEMENT EXECUTE FUNCTION cubeqc_count_cubes();
    INSERT INTO cube_counts
    SELECT station, state, coalesce(verdict, ''), coalesce(category, 0), count(*) FROM cubes GROUP BY 1, 2, 3, 4;
    -- A station's last stop, for `fleet status`.
    CREATE INDEX events_stops ON events (station, utc DESC, local_id DESC) WHERE kind = 'stop';
",
    "
    -- Version 3: one truth across stations and years.
    -- Criteria by fingerprint, each text once; the server checks that a text is its fingerprint's.
    CREATE TABLE criteria (
        fingerprint TEXT PRIMARY KEY, categories INTEGER NOT NULL, text TEXT NOT NULL,
        CHECK (fingerprint = left(encode(sha256(convert_to(text, 'UTF8')), 'hex'), 12))
    );
    -- A station's databases: made at creation, or adopted by a lead after a restore.
    CREATE TABLE instances (
        station TEXT NOT NULL, instance TEXT NOT NULL, parent TEXT, adopted_by TEXT, reason TEXT,
        first_seen TIMESTAMPTZ NOT NULL DEFAULT now(),
        PRIMARY KEY (station, instance)
    );
    -- The instance that forwards now ('' for rows sent before instances existed, until the
    -- station's database claims them).
    ALTER TABLE stations ADD COLUMN instance TEXT NOT NULL DEFAULT '';
    ALTER TABLE sync_state ADD COLUMN instance TEXT NOT NULL DEFAULT '';
    ALTER TABLE sync_state ADD COLUMN last_cube BIGINT;
    ALTER TABLE sync_state ADD COLUMN last_cube_key TEXT;
    ALTER TABLE sync_state DROP CONSTRAINT sync_state_pkey, ADD PRIMARY KEY (station, instance);
    UPDATE sync_state s SET last_cube = c.local_id,
        last_cube_key = c.label || ' ' || to_char(c.loaded AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"')
      FROM (SELECT DISTINCT ON (station) station, local_id, label, loaded FROM cubes ORDER BY station, local_id DESC) c
      WHERE c.station = s.station;
    ALTER TABLE runs ADD COLUMN instance TEXT NOT NULL DEFAULT '';
    ALTER TABLE runs DROP CONSTRAINT runs_pkey, ADD PRIMARY KEY (station, instance, local_id);
    ALTER TABLE cubes ADD COLUMN instance TEXT NOT NULL DEFAULT '';
    ALTER TABLE cubes DROP CONSTRAINT cubes_pkey, ADD PRIMARY KEY (station, instance, local_id);
    ALTER TABLE cubes DROP CONSTRAINT cubes_station_label_key, ADD UNIQUE (station, instance, label);
    ALTER TABLE cubes ADD COLUMN criteria TEXT;
    ALTER TABLE cubes ADD COLUMN effective_verdict TEXT;
    ALTER TABLE cubes ADD COLUMN superseded BOOLEAN NOT NULL DEFAULT false;
    ALTER TABLE faces ADD COLUMN instance TEXT NOT NULL DEFAULT '';
    ALTER TABLE faces DROP CONSTRAINT faces_pkey, ADD PRIMARY KEY (station, instance, cube_local_id, camera);
    ALTER TABLE decisions ADD COLUMN instance TEXT NOT NULL DEFAULT '';
    ALTER TABLE decisions ADD COLUMN cube_instance TEXT NOT NULL DEFAULT '';
    ALTER TABLE decisions DROP CONSTRAINT decisions_pkey, ADD PRIMARY KEY (station, instance, local_id);
    ALTER TABLE events ADD COLUMN instance TEXT NOT NULL DEFAULT '';
    ALTER TABLE events DROP CONSTRAINT events_pkey, ADD PRIMARY KEY (station, instance, local_id);
    ALTER TABLE slots ADD COLUMN criteria TEXT;
    CREATE TABLE remeasurements (
        station TEXT NOT NULL, instance TEXT NOT NULL, local_id BIGINT NOT NULL, cube_local_id BIGINT NOT NULL,
        queued TIMESTAMPTZ NOT NULL, queued_by TEXT NOT NULL, measured TIMESTAMPTZ, verdict TEXT, reasons TEXT,
        new_cube_local_id BIGINT,
        PRIMARY KEY (station, instance, local_id)
    );
    -- The index the backfill below looks decisions up by, made first (a year's record is 40 M
    -- cubes: without it each cube's lookup reads every decision).
    CREATE INDEX decisions_cube ON decisions (station, cube_local_id, utc DESC, local_id DESC);
    -- Cubes sent before this version: criteria unproven; effective verdict from the decisions
    -- the server has.
    UPDATE cubes SET criteria = 'unknown' WHERE verdict IS NOT NULL;
    UPDATE cubes c SET effective_verdict = coalesce(
        (SELECT CASE d.decision WHEN 'accept' THEN 'acceptable' ELSE 'defective' END FROM decisions d
          WHERE d.station = c.station AND d.cube_local_id = c.local_id AND d.decision IN ('accept', 'reject')
          ORDER BY d.utc DESC, d.local_id DESC LIMIT 1),
        c.verdict);
    -- The counts, again: per criteria and by effective verdict; a superseded cube is counted under
    -- state 'superseded' (never sorted, never in an inventory).
    DROP TRIGGER cubes_counted_insert ON cubes;
    DROP TRIGGER cubes_counted_update ON cubes;
    DROP TRIGGER cubes_counted_delete ON cubes;
    DROP FUNCTION cubeqc_count_cubes();
    DROP TABLE cube_counts;
    CREATE TABLE cube_counts (
        station TEXT NOT NULL, criteria TEXT NOT NULL, state TEXT NOT NULL, verdict TEXT NOT NULL,
        category SMALLINT NOT NULL, count BIGINT NOT NULL,
        PRIMARY KEY (station, criteria, state, verdict, category)
    );
    CREATE FUNCTION cubeqc_count_cubes() RETURNS trigger LANGUAGE plpgsql SECURITY DEFINER
    SET search_path = pg_catalog, public AS $$
    BEGIN
        IF TG_OP = 'INSERT' THEN
            INSERT INTO cube_counts AS k
            SELECT station, criteria, state, verdict, category, sum(n) FROM (SELECT station, coalesce(criteria, '') AS criteria, CASE WHEN superseded THEN 'superseded' ELSE state END AS state,
                    coalesce(effective_verdict, '') AS verdict, coalesce(category, 0) AS category, 1 AS n FROM new_rows) d
            GROUP BY 1, 2, 3, 4, 5
            ON CONFLICT (station, criteria, state, verdict, category) DO UPDATE SET count = k.count + EXCLUDED.count;
        ELSIF TG_OP = 'UPDATE' THEN
            INSERT INTO cube_counts AS k
            SELECT station, criteria, state, verdict, category, sum(n) FROM (
                SELECT station, coalesce(criteria, '') AS criteria, CASE WHEN superseded THEN 'superseded' ELSE state END AS state,
                    coalesce(effective_verdict, '') AS verdict, coalesce(category, 0) AS category, 1 AS n FROM new_rows
                UNION ALL
                SELECT station, coalesce(criteria, '') AS criteria, CASE WHEN superseded THEN 'superseded' ELSE state END AS state,
                    coalesce(effective_verdict, '') AS verdict, coalesce(category, 0) AS category, -1 AS n FROM old_rows
            ) d GROUP BY 1, 2, 3, 4, 5 HAVING sum(n) <> 0
            ON CONFLICT (station, criteria, state, verdict, category) DO UPDATE SET count = k.count + EXCLUDED.count;
        ELSE
            INSERT INTO cube_counts AS k
            SELECT station, criteria, state, verdict, category, sum(n) FROM (SELECT station, coalesce(criteria, '') AS criteria, CASE WHEN superseded THEN 'superseded' ELSE state END AS state,
                    coalesce(effective_verdict, '') AS verdict, coalesce(category, 0) AS category, -1 AS n FROM old_rows) d
            GROUP BY 1, 2, 3, 4, 5
            ON CONFLICT (station, criteria, state, verdict, category) DO UPDATE SET count = k.count + EXCLUDED.count;
        END IF;
        RETURN NULL;
    END $$;
    CREATE TRIGGER cubes_counted_insert AFTER INSERT ON cubes REFERENCING NEW TABLE AS new_rows
        FOR EACH STATEMENT EXECUTE FUNCTION cubeqc_count_cubes();
    CREATE TRIGGER cubes_counted_update AFTER UPDATE ON cubes REFERENCING OLD TABLE AS old_rows NEW TABLE AS new_rows
        FOR EACH STATEMENT EXECUTE FUNCTION cubeqc_count_cubes();
    CREATE TRIGGER cubes_counted_delete AFTER DELETE ON cubes REFERENCING OLD TABLE AS old_rows
        FOR EACH STATEMENT EXECUTE FUNCTION cubeqc_count_cubes();
    INSERT INTO cube_counts
    SELECT station, coalesce(criteria, ''), CASE WHEN superseded THEN 'superseded' ELSE state END,
        coalesce(effective_verdict, ''), coalesce(category, 0), count(*)
    FROM cubes GROUP BY 1, 2, 3, 4, 5;
",
    "
    -- Version 4: a push token, refusals on the record, a uid per cube, and a station that only
    -- appends its own rows: its place in the record (its instances, the instance that forwards,
    -- its mark and token) changes only through the functions below, which check the caller
    -- (`session_user`) and record what they did. Written to be run again after an interruption.
    ALTER TABLE cubes ADD COLUMN IF NOT EXISTS uid TEXT;
    ALTER TABLE sync_state ADD COLUMN IF NOT EXISTS token TEXT;
    ALTER TABLE sync_state ADD COLUMN IF NOT EXISTS token_utc TIMESTAMPTZ;
    ALTER TABLE instances ADD COLUMN IF NOT EXISTS called_by TEXT;
    ALTER TABLE instances ADD COLUMN IF NOT EXISTS client TEXT;
    CREATE TABLE IF NOT EXISTS refusals (
        id BIGSERIAL PRIMARY KEY,
        station TEXT NOT NULL, instance TEXT NOT NULL,
        since TIMESTAMPTZ NOT NULL DEFAULT now(), last TIMESTAMPTZ NOT NULL DEFAULT now(),
        attempts BIGINT NOT NULL DEFAULT 1, why TEXT NOT NULL,
        resolved TIMESTAMPTZ, resolved_by TEXT
    );
    CREATE UNIQUE INDEX IF NOT EXISTS refusals_open ON refusals (station, instance) WHERE resolved IS NULL;

    -- The uid of a cube sent before cubes had uids: the station's migration derives the same one
    -- (`legacy_cube_uid`: SHA-256 of \"instance id label loaded\", a UUIDv8).
    CREATE OR REPLACE FUNCTION cubeqc_legacy_uid(p_instance TEXT, p_id BIGINT, p_label TEXT, p_loaded TIMESTAMPTZ)
    RETURNS TEXT LANGUAGE sql STABLE SET search_path = pg_catalog, pg_temp AS $$
        SELECT substr(h, 1, 8) || '-' || substr(h, 9, 4) || '-8' || substr(h, 14, 3) || '-'
            || to_hex((get_byte(decode(substr(h, 17, 2), 'hex'), 0) & 63) | 128) || substr(h, 19, 2) || '-'
            || substr(h, 21, 12)
        FROM (SELECT encode(sha256(convert_to(p_instance || ' ' || p_id || ' ' || p_label || ' '
              || to_char(p_loaded AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS\"Z\"'), 'UTF8')), 'hex') AS h) x
    $$;

    -- A refusal, kept (one open row per station and instance, its attempts counted).
    CREATE OR REPLACE FUNCTION cubeqc_refuse(p_station TEXT, p_instance TEXT, p_why TEXT) RETURNS VOID
    LANGUAGE sql SECURITY DEFINER SET search_path = pg_catalog, public, pg_temp AS $$
        INSERT INTO refusals AS r (station, instance, why) VALUES (p_station, p_instance, p_why)
        ON CONFLICT (station, instance) WHERE resolved IS NULL
        DO UPDATE SET last = now(), attempts = r.attempts + 1, why = EXCLUDED.why;
    $$;

    -- Connect: may database `p_instance`, holding push tokens `p_committed` and `p_pending`,
    -- continue the caller's record? Where the server holds a token for the instance, only that
    -- token is accepted; before tokens (a record of schema 3) the station's own proof stands
    -- (`p_proof` is NULL when its change counter reached the mark and the last cube matched,
    -- else why not). A station's first database is registered; rows sent before instances
    -- existed are claimed (and given uids). Every refusal is recorded.
    CREATE OR REPLACE FUNCTION cubeqc_connect(p_instance TEXT, p_committed TEXT, p_pending TEXT, p_proof TEXT)
    RETURNS TABLE (accepted BOOLEAN, mark BIGINT, token TEXT, central_instance TEXT, why TEXT)
    LANGUAGE plpgsql SECURITY DEFINER SET search_path = pg_catalog, public, pg_temp AS $$
    DECLARE
        me TEXT := session_user;
        cur TEXT;
        st RECORD;
        marks INTEGER;
        reason TEXT;
    BEGIN
        SELECT s.instance INTO cur FROM stations s WHERE s.name = me FOR UPDATE;
        SELECT * INTO st FROM sync_state s WHERE s.station = me AND s.instance = p_instance FOR UPDATE;
        IF FOUND THEN
            IF coalesce(cur, '') NOT IN ('', p_instance) THEN
                reason := 'another database of this station was adopted after it';
            ELSIF st.token IS NOT NULL THEN
                IF st.token = p_committed OR st.token = p_pending THEN
                    RETURN QUERY SELECT true, st.last_seq, st.token, p_instance, NULL::TEXT;
                    RETURN;
                END IF;
                reason := 'its push token is not the one of the last push the server committed: a database restored '
                    || 'from a backup, or a copy of it that another copy has pushed past';
            ELSIF p_proof IS NULL THEN
                RETURN QUERY SELECT true, st.last_seq, NULL::TEXT, p_instance, NULL::TEXT;
                RETURN;
            ELSE
                reason := p_proof;
            END IF;
            PERFORM cubeqc_refuse(me, p_instance, reason);
            RETURN QUERY SELECT false, (SELECT s.last_seq FROM sync_state s WHERE s.station = me
                AND s.instance = coalesce(nullif(cur, ''), p_instance)), NULL::TEXT, coalesce(nullif(cur, ''), p_instance), reason;
            RETURN;
        END IF;
        SELECT count(*) INTO marks FROM sync_state s WHERE s.station = me;
        SELECT * INTO st FROM sync_state s WHERE s.station = me AND s.instance = '';
        IF marks = 0 OR (marks = 1 AND FOUND AND p_proof IS NULL) THEN
            IF marks = 1 THEN
                UPDATE runs SET instance = p_instance WHERE station = me AND instance = '';
                UPDATE cubes SET instance = p_instance, uid = cubeqc_legacy_uid(p_instance, local_id, label, loaded)
                    WHERE station = me AND instance = '';
                UPDATE faces SET instance = p_instance WHERE station = me AND instance = '';
                UPDATE decisions SET instance = p_instance WHERE station = me AND instance = '';
                UPDATE decisions SET cube_instance = p_instance WHERE station = me AND cube_instance = '';
                UPDATE events SET instance = p_instance WHERE station = me AND instance = '';
                DELETE FROM sync_state WHERE station = me AND instance = '';
            END IF;
            INSERT INTO instances (station, instance, called_by, client)
                VALUES (me, p_instance, session_user, inet_client_addr()::TEXT) ON CONFLICT DO NOTHING;
            INSERT INTO sync_state (station, instance, last_seq) VALUES (me, p_instance, coalesce(st.last_seq, 0));
            INSERT INTO stations (name, instance) VALUES (me, p_instance)
                ON CONFLICT (name) DO UPDATE SET instance = EXCLUDED.instance;
            RETURN QUERY SELECT true, coalesce(st.last_seq, 0::BIGINT), NULL::TEXT, p_instance, NULL::TEXT;
            RETURN;
        END IF;
        reason := CASE WHEN marks = 1 AND FOUND THEN p_proof
            ELSE 'the central record has another database for this station' END;
        PERFORM cubeqc_refuse(me, p_instance, reason);
        RETURN QUERY SELECT false, (SELECT s.last_seq FROM sync_state s WHERE s.station = me
                AND s.instance = coalesce(nullif(cur, ''), '')),
            NULL::TEXT, coalesce(nullif(cur, ''), '(from before instances)'), reason;
    END $$;

    -- The end of a push, in its transaction: the mark moves and the token changes, only when the
    -- token is still the one this connection was accepted with (else another copy of the
    -- database pushed meanwhile, and the whole batch is rolled back).
    CREATE OR REPLACE FUNCTION cubeqc_push(p_instance TEXT, p_token TEXT, p_new_token TEXT, p_up_to BIGINT,
        p_last_cube BIGINT, p_last_cube_key TEXT, p_pending BIGINT, p_software TEXT)
    RETURNS VOID LANGUAGE plpgsql SECURITY DEFINER SET search_path = pg_catalog, public, pg_temp AS $$
    DECLARE
        me TEXT := session_user;
        st RECORD;
    BEGIN
        SELECT * INTO st FROM sync_state s WHERE s.station = me AND s.instance = p_instance FOR UPDATE;
        IF NOT FOUND OR (SELECT instance FROM stations WHERE name = me) IS DISTINCT FROM p_instance THEN
            RAISE EXCEPTION 'station %: database instance % does not continue the central record: nothing of this batch was written', me, p_instance
                USING ERRCODE = 'P0001', HINT = 'cubeqc-refused';
        END IF;
        IF st.token IS DISTINCT FROM p_token THEN
            RAISE EXCEPTION 'station %: another copy of database instance % pushed while this one was connected: nothing of this batch was written', me, p_instance
                USING ERRCODE = 'P0001', HINT = 'cubeqc-refused';
        END IF;
        IF length(coalesce(p_new_token, '')) < 32 THEN
            RAISE EXCEPTION 'station %: a push carries a new token of 32 hex digits', me;
        END IF;
        UPDATE sync_state SET last_seq = GREATEST(last_seq, p_up_to),
            last_cube = coalesce(p_last_cube, last_cube), last_cube_key = coalesce(p_last_cube_key, last_cube_key),
            token = p_new_token, token_utc = now()
        WHERE station = me AND instance = p_instance;
        UPDATE stations SET last_seen = now(), pending = p_pending, software = p_software WHERE name = me;
    END $$;

    -- Adoption: a database the server refused continues as a new instance, by a lead's act
    -- (`p_by`, checked by the station's own record) with a reason. Refused when the server has
    -- no open refusal of that database: an adoption cannot be made up for a database in use.
    CREATE OR REPLACE FUNCTION cubeqc_adopt(p_refused TEXT, p_new TEXT, p_token TEXT, p_by TEXT, p_reason TEXT)
    RETURNS TEXT LANGUAGE plpgsql SECURITY DEFINER SET search_path = pg_catalog, public, pg_temp AS $$
    DECLARE
        me TEXT := session_user;
        prev TEXT;
    BEGIN
        SELECT instance INTO prev FROM stations WHERE name = me FOR UPDATE;
        IF NOT FOUND THEN
            RAISE EXCEPTION 'station %: not in the central record: nothing to adopt', me;
        END IF;
        IF NOT EXISTS (SELECT 1 FROM refusals WHERE station = me AND instance = p_refused AND resolved IS NULL) THEN
            RAISE EXCEPTION 'station %: the server has not refused database instance %: nothing to adopt', me, p_refused;
        END IF;
        IF length(trim(coalesce(p_by, ''))) = 0 OR length(trim(coalesce(p_reason, ''))) = 0 THEN
            RAISE EXCEPTION 'station %: an adoption names the lead and the reason', me;
        END IF;
        IF length(coalesce(p_token, '')) < 32 OR EXISTS (SELECT 1 FROM instances WHERE instance = p_new) THEN
            RAISE EXCEPTION 'station %: instance % is not a new instance with a push token', me, p_new;
        END IF;
        INSERT INTO instances (station, instance, parent, adopted_by, reason, called_by, client)
            VALUES (me, p_new, prev, p_by, p_reason, session_user, inet_client_addr()::TEXT);
        INSERT INTO sync_state (station, instance, last_seq, token, token_utc) VALUES (me, p_new, 0, p_token, now());
        UPDATE stations SET instance = p_new WHERE name = me;
        UPDATE refusals SET resolved = now(), resolved_by = p_by WHERE station = me AND resolved IS NULL;
        RETURN prev;
    END $$;
",
    "
    -- Version 5: a criteria text's category count is the one it is sent with. The count follows
    -- from the text's four cut lists (3 axes x (u cuts + 1)(v cuts + 1) per face, both faces);
    -- NULL when a list is missing.
    CREATE OR REPLACE FUNCTION cubeqc_cut_count(p_text TEXT, p_key TEXT) RETURNS INTEGER
    LANGUAGE sql IMMUTABLE SET search_path = pg_catalog, pg_temp AS $$
        SELECT CASE WHEN m IS NULL THEN NULL WHEN btrim(m[1]) = '' THEN 0
                    ELSE cardinality(string_to_array(m[1], ',')) END
        FROM (SELECT regexp_match(p_text, '(?n)^categories\\.' || p_key || '_cuts_mm = \\[([^]]*)\\]$') AS m) s
    $$;
    CREATE OR REPLACE FUNCTION cubeqc_criteria_categories(p_text TEXT) RETURNS INTEGER
    LANGUAGE sql IMMUTABLE SET search_path = pg_catalog, public, pg_temp AS $$
        SELECT 3 * (cubeqc_cut_count(p_text, 'x_face_u') + 1) * (cubeqc_cut_count(p_text, 'x_face_v') + 1)
                 * (cubeqc_cut_count(p_text, 'y_face_u') + 1) * (cubeqc_cut_count(p_text, 'y_face_v') + 1)
    $$;
    CREATE OR REPLACE FUNCTION cubeqc_check_criteria() RETURNS trigger
    LANGUAGE plpgsql SET search_path = pg_catalog, public, pg_temp AS $$
    DECLARE
        n INTEGER := cubeqc_criteria_categories(NEW.text);
    BEGIN
        IF n IS DISTINCT FROM NEW.categories THEN
            RAISE EXCEPTION 'criteria %: the text has % categories, not the % it was sent with', NEW.fingerprint,
                coalesce(n::TEXT, 'no readable count of'), NEW.categories USING ERRCODE = 'check_violation';
        END IF;
        RETURN NEW;
    END $$;
    DO $$
    DECLARE
        bad TEXT;
    BEGIN
        SELECT string_agg(fingerprint, ', ') INTO bad FROM criteria
            WHERE categories IS DISTINCT FROM cubeqc_criteria_categories(text);
        IF bad IS NOT NULL THEN
            RAISE EXCEPTION 'criteria % in the record: the category count is not the text''s', bad;
        END IF;
    END $$;
    DROP TRIGGER IF EXISTS criteria_categories ON criteria;
    CREATE TRIGGER criteria_categories BEFORE INSERT OR UPDATE ON criteria
        FOR EACH ROW EXECUTE FUNCTION cubeqc_check_criteria();
",
    "
    -- Version 6: a second look names the instance of its cube and of the cube it made, as a
    -- decision does: an adopted database's second looks are of cubes the record may hold under
    -- the earlier instance. Rows from before: the writer's own cube where it had one of that id
    -- loaded by then, else the cube of the instance it was adopted from.
    ALTER TABLE remeasurements ADD COLUMN IF NOT EXISTS cube_instance TEXT;
    ALTER TABLE remeasurements ADD COLUMN IF NOT EXISTS new_cube_instance TEXT;
    UPDATE remeasurements r SET cube_instance = CASE
        WHEN EXISTS (SELECT 1 FROM cubes c WHERE c.station = r.station AND c.instance = r.instance
                       AND c.local_id = r.cube_local_id AND c.loaded <= r.queued) THEN r.instance
        ELSE coalesce((SELECT i.parent FROM instances i WHERE i.station = r.station AND i.instance = r.instance),
                      r.instance)
        END
    WHERE r.cube_instance IS NULL;
    UPDATE remeasurements SET new_cube_instance = instance
        WHERE new_cube_local_id IS NOT NULL AND new_cube_instance IS NULL;
    ALTER TABLE remeasurements ALTER COLUMN cube_instance SET NOT NULL;
",
];

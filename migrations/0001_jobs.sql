-- hemirad's job store and queue (src/server/pg). Applied at startup by every node, under sqlx's
-- migration lock; never edited once released: a change is a new numbered file.

-- One row per job: the record, the queue and the lease.
CREATE TABLE hemirad_jobs (
    id                uuid PRIMARY KEY,
    -- Submission order: workers claim the lowest first.
    seq               bigserial NOT NULL UNIQUE,
    state             text NOT NULL CHECK (state IN ('queued', 'running', 'converged', 'stopped', 'cancelled', 'failed')),
    -- The record's revision (its ETag and event ids) and attempt, as JobRecord has them.
    revision          bigint NOT NULL,
    attempt           integer NOT NULL,
    -- Settings in their serde form (the API's names) and the scene summary.
    settings          jsonb NOT NULL,
    scene             jsonb NOT NULL,
    -- Times of the record, nanoseconds since the Unix epoch, from the clock of the node that made
    -- the change (as the record holds them); leases use the database's clock alone.
    created_ns        bigint NOT NULL,
    started_ns        bigint,
    finished_ns       bigint,
    expires_ns        bigint,
    retention_ns      bigint NOT NULL,
    -- Progress of the latest snapshot.
    shots             bigint NOT NULL,
    unshot_fraction   double precision NOT NULL,
    elapsed_ns        bigint NOT NULL,
    elements          bigint NOT NULL,
    snapshot          bigint NOT NULL,
    stop              text,
    reason            text,
    request_id        text,
    idempotency_key   text UNIQUE,
    idempotency_fp    bytea,
    -- The queue: how often a worker took the job, how many of those ended with its lease running
    -- out, who holds it and until when, and whether a client asked it to stop.
    claims            integer NOT NULL DEFAULT 0,
    lost_leases       integer NOT NULL DEFAULT 0,
    locked_by         text,
    locked_until      timestamptz,
    cancel_requested  boolean NOT NULL DEFAULT false
);

CREATE INDEX hemirad_jobs_claimable ON hemirad_jobs (seq) WHERE state IN ('queued', 'running');
CREATE INDEX hemirad_jobs_expires ON hemirad_jobs (expires_ns) WHERE expires_ns IS NOT NULL;
CREATE INDEX hemirad_jobs_finished ON hemirad_jobs (finished_ns) WHERE finished_ns IS NOT NULL;

-- The submission a job was made from (a sealed postcard blob, as --data-dir's upload.bin): every
-- worker rebuilds the job's model from it.
CREATE TABLE hemirad_submissions (
    job_id  uuid PRIMARY KEY REFERENCES hemirad_jobs (id) ON DELETE CASCADE,
    source  bytea NOT NULL
);

-- A finished job's default view in every output format, byte for byte as first served.
CREATE TABLE hemirad_results (
    job_id  uuid NOT NULL REFERENCES hemirad_jobs (id) ON DELETE CASCADE,
    format  text NOT NULL,
    bytes   bytea NOT NULL,
    PRIMARY KEY (job_id, format)
);

-- A finished job's last snapshot (sealed postcard, as --data-dir's snapshot.bin).
CREATE TABLE hemirad_final_snapshots (
    job_id  uuid PRIMARY KEY REFERENCES hemirad_jobs (id) ON DELETE CASCADE,
    version bigint NOT NULL,
    snapshot bytea NOT NULL
);

-- Wake-ups: a job to claim (hemirad_work), a job changed (hemirad_job, payload its id), a job to
-- stop (hemirad_cancel, payload its id: cancelled or deleted).
CREATE FUNCTION hemirad_notify() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF TG_OP = 'DELETE' THEN
        PERFORM pg_notify('hemirad_cancel', OLD.id::text);
        PERFORM pg_notify('hemirad_job', OLD.id::text);
        RETURN OLD;
    END IF;
    IF NEW.state = 'queued' THEN
        PERFORM pg_notify('hemirad_work', '');
    END IF;
    IF TG_OP = 'UPDATE' AND NEW.cancel_requested AND NOT OLD.cancel_requested THEN
        PERFORM pg_notify('hemirad_cancel', NEW.id::text);
    END IF;
    IF TG_OP = 'INSERT' OR NEW.revision <> OLD.revision THEN
        PERFORM pg_notify('hemirad_job', NEW.id::text);
    END IF;
    RETURN NEW;
END $$;

CREATE TRIGGER hemirad_jobs_notify AFTER INSERT OR UPDATE OR DELETE ON hemirad_jobs
    FOR EACH ROW EXECUTE FUNCTION hemirad_notify();

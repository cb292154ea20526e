-- Snapshots of running jobs, so that every API node shows a job another node solves: the latest
-- one a worker stored (at a bounded rate), its per-element values (to render any view) and its
-- default image (served as it is).
CREATE TABLE hemirad_snapshots (
    job_id   uuid PRIMARY KEY REFERENCES hemirad_jobs (id) ON DELETE CASCADE,
    attempt  integer NOT NULL,
    version  bigint NOT NULL,
    snapshot bytea NOT NULL,
    image    bytea NOT NULL
);

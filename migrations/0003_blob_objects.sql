-- With --blob-store, snapshots and results live in an object store (src/server/pg/blobs.rs) and
-- their rows name the object instead of holding the bytes: each value is exactly one of the two.
ALTER TABLE hemirad_results
    ALTER COLUMN bytes DROP NOT NULL,
    ADD COLUMN object text,
    ADD CONSTRAINT hemirad_results_bytes_or_object CHECK ((bytes IS NULL) <> (object IS NULL));

ALTER TABLE hemirad_final_snapshots
    ALTER COLUMN snapshot DROP NOT NULL,
    ADD COLUMN object text,
    ADD CONSTRAINT hemirad_final_snapshots_bytes_or_object CHECK ((snapshot IS NULL) <> (object IS NULL));

ALTER TABLE hemirad_snapshots
    ALTER COLUMN snapshot DROP NOT NULL,
    ALTER COLUMN image DROP NOT NULL,
    ADD COLUMN snapshot_object text,
    ADD COLUMN image_object text,
    ADD CONSTRAINT hemirad_snapshots_snapshot_bytes_or_object CHECK ((snapshot IS NULL) <> (snapshot_object IS NULL)),
    ADD CONSTRAINT hemirad_snapshots_image_bytes_or_object CHECK ((image IS NULL) <> (image_object IS NULL));

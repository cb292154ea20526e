//! Format 1 of the data directory, read only to migrate it: its sealed files were a hand-made
//! length-prefixed encoding (little-endian `u64` lengths and numbers, `u8` tags), and `job.json`
//! listed exactly three results. [`migrate`] rewrites every job folder in the current format, each
//! file atomically and idempotently (a file already converted is left alone), so a migration cut
//! short by a crash simply runs again at the next start; the marker is rewritten last.

use super::super::job::{SnapshotValues, Source, SourceKind};
use super::files::{self, unseal, write_atomic};
use crate::color::{Irradiance, Power, Radiosity, Rgb};
use crate::output::Format;
use crate::solver::{Energy, Progress, StopReason};
use axum::body::Bytes;
use std::fs;
use std::path::Path;
use std::time::Duration;

const UPLOAD_MAGIC: &[u8; 8] = b"HMRDUPL1";
const SNAPSHOT_MAGIC: &[u8; 8] = b"HMRDSNP1";

/// Reads a format-1 sealed file's fields in order.
struct Fields<'a>(&'a [u8]);

impl<'a> Fields<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        if self.0.len() < n {
            return Err("a field runs past the end".into());
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Ok(head)
    }

    fn u64(&mut self) -> Result<u64, String> {
        let mut a = [0u8; 8];
        a.copy_from_slice(self.take(8)?);
        Ok(u64::from_le_bytes(a))
    }

    fn f64(&mut self) -> Result<f64, String> {
        self.u64().map(f64::from_bits)
    }

    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }

    fn chunk(&mut self) -> Result<&'a [u8], String> {
        let n = usize::try_from(self.u64()?).map_err(|_| "a length does not fit in memory".to_string())?;
        self.take(n)
    }

    fn string(&mut self) -> Result<String, String> {
        String::from_utf8(self.chunk()?.to_vec()).map_err(|_| "a name is not UTF-8".to_string())
    }

    fn rgb(&mut self) -> Result<Rgb, String> {
        Ok(Rgb { r: self.f64()?, g: self.f64()?, b: self.f64()? })
    }
}

fn read_source(bytes: &[u8]) -> Result<Source, String> {
    let mut f = Fields(unseal(bytes, UPLOAD_MAGIC)?);
    let kind = match f.u8()? {
        0 => SourceKind::Glb,
        1 => SourceKind::Gltf,
        2 => SourceKind::Multipart,
        k => return Err(format!("unknown submission kind {k}")),
    };
    let file = f.string()?;
    let mut parts = Vec::new();
    for _ in 0..f.u64()? {
        let name = f.string()?;
        parts.push((name, Bytes::copy_from_slice(f.chunk()?)));
    }
    let scene = Bytes::copy_from_slice(f.chunk()?);
    Ok(Source { kind, file, scene, parts })
}

fn read_snapshot(bytes: &[u8]) -> Result<SnapshotValues, String> {
    let mut f = Fields(unseal(bytes, SNAPSHOT_MAGIC)?);
    let (version, shots, unshot_fraction) = (f.u64()?, f.u64()?, f.f64()?);
    let elapsed = Duration::from_nanos(f.u64()?);
    let elements = usize::try_from(f.u64()?).map_err(|_| "element count out of range".to_string())?;
    let stop = match f.u8()? {
        0 => None,
        1 => Some(StopReason::Converged),
        2 => Some(StopReason::MaxShots),
        3 => Some(StopReason::TimeLimit),
        4 => Some(StopReason::Cancelled),
        c => return Err(format!("unknown stop reason {c}")),
    };
    let mut c = [Rgb::default(); 7];
    for x in &mut c {
        *x = f.rgb()?;
    }
    let max_row_sum = f.f64()?;
    let (n_display, n_radiosity) = (f.u64()?, f.u64()?);
    if n_display.saturating_add(n_radiosity).saturating_mul(24) != f.0.len() as u64 {
        return Err("its element counts do not match its length".into());
    }
    let display = (0..n_display).map(|_| f.rgb().map(Radiosity)).collect::<Result<_, _>>()?;
    let radiosity = (0..n_radiosity).map(|_| f.rgb().map(Radiosity)).collect::<Result<_, _>>()?;
    Ok(SnapshotValues {
        version,
        display,
        radiosity,
        progress: Progress { shots, unshot_fraction, elapsed, elements },
        energy: Energy {
            emitted: Power(c[0]),
            shot: Power(c[1]),
            reflected: Power(c[2]),
            absorbed: Power(c[3]),
            escaped: Power(c[4]),
            unshot: Power(c[5]),
        },
        ambient: Irradiance(c[6]),
        max_row_sum,
        stop,
    })
}

/// A format-1 `job.json` as the current format: `results` lists its files by name.
fn convert_record(bytes: &[u8]) -> Result<Option<Vec<u8>>, String> {
    let mut v: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
    if v["format"] != 1 {
        return Ok(None);
    }
    v["format"] = super::FORMAT.into();
    if let Some(results) = v.get_mut("results").and_then(|r| r.as_object_mut()) {
        let mut files = serde_json::Map::new();
        for (old, format) in [("png", Format::PNG), ("exr", Format::EXR), ("report", Format::REPORT)] {
            if let Some(seal) = results.remove(old) {
                files.insert(format.file_name().to_owned(), seal);
            }
        }
        results.insert("files".into(), files.into());
    }
    serde_json::to_vec_pretty(&v).map(Some).map_err(|e| e.to_string())
}

/// Converts one job folder; returns how many files it rewrote.
fn migrate_job(dir: &Path) -> Result<usize, String> {
    let mut rewritten = 0;
    let read = |name: &str| fs::read(dir.join(name)).ok();
    let mut write = |name: &str, body: &mut dyn FnMut(&mut dyn std::io::Write) -> std::io::Result<()>| {
        write_atomic(dir, name, body).map_err(|e| format!("cannot write {name}: {e}"))?;
        rewritten += 1;
        Ok::<_, String>(())
    };
    if let Some(bytes) = read(super::UPLOAD).filter(|b| b.starts_with(UPLOAD_MAGIC)) {
        let source = read_source(&bytes).map_err(|e| format!("{}: {e}", super::UPLOAD))?;
        write(super::UPLOAD, &mut |w| files::write_source(w, &source))?;
    }
    if let Some(bytes) = read(super::SNAPSHOT).filter(|b| b.starts_with(SNAPSHOT_MAGIC)) {
        let snap = read_snapshot(&bytes).map_err(|e| format!("{}: {e}", super::SNAPSHOT))?;
        write(super::SNAPSHOT, &mut |w| files::write_snapshot(w, &snap))?;
    }
    if let Some(bytes) = read(super::RECORD) {
        if let Some(json) = convert_record(&bytes).map_err(|e| format!("{}: {e}", super::RECORD))? {
            write(super::RECORD, &mut |w| w.write_all(&json))?;
        }
    }
    Ok(rewritten)
}

/// Rewrites every job folder under `jobs_dir` in the current format. A folder that cannot be
/// converted is left as it is (recovery then sets it aside); returns (folders converted, folders
/// left).
pub(super) fn migrate(jobs_dir: &Path) -> std::io::Result<(usize, usize)> {
    let (mut converted, mut left) = (0, 0);
    for entry in fs::read_dir(jobs_dir)?.flatten() {
        let dir = entry.path();
        if !dir.is_dir() {
            continue;
        }
        match migrate_job(&dir) {
            Ok(_) => converted += 1,
            Err(reason) => {
                tracing::warn!(folder = %dir.display(), %reason, "cannot migrate a job folder from format 1");
                left += 1;
            }
        }
    }
    Ok((converted, left))
}

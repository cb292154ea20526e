//! The data directory's files: atomic writes, SHA-256 seals, and the sealed binary files
//! (`upload.bin`, `snapshot.bin`), which are postcard encodings of the shapes below behind a magic
//! number and before a SHA-256 of everything in front of it.

use super::super::job::{SnapshotValues, Source, SourceKind};
use crate::color::{Irradiance, Power, Radiosity, Rgb};
use crate::solver::{Energy, Progress, StopReason};
use axum::body::Bytes;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

pub(super) const UPLOAD_MAGIC: &[u8; 8] = b"HMRDUPL2";
pub(super) const SNAPSHOT_MAGIC: &[u8; 8] = b"HMRDSNP2";
/// Bytes of the SHA-256 that ends a sealed file.
const DIGEST: usize = 32;

/// Writes what `body` produces to `dir/name` atomically: a temporary file in the same folder,
/// fsync, rename over the name, fsync of the folder. After a crash the file is its old version or
/// its new one, never a mix.
pub(super) fn write_atomic(
    dir: &Path,
    name: &str,
    body: &mut dyn FnMut(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.{}-{n}.tmp", std::process::id()));
    let result = (|| {
        let mut file = OpenOptions::new().write(true).create_new(true).open(&tmp)?;
        {
            let mut w = BufWriter::with_capacity(1 << 16, &mut file);
            body(&mut w)?;
            w.flush()?;
        }
        file.sync_all()?;
        fs::rename(&tmp, dir.join(name))?;
        sync_dir(dir)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

pub(super) fn sync_dir(dir: &Path) -> io::Result<()> {
    File::open(dir)?.sync_all()
}

/// Whether a file name is that of an interrupted atomic write.
pub(super) fn is_temp(name: &str) -> bool {
    name.starts_with('.') && name.ends_with(".tmp")
}

/// A result file as `job.json` records it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub(super) struct Seal {
    pub bytes: u64,
    pub sha256: String,
}

impl Seal {
    pub fn of(b: &[u8]) -> Seal {
        Seal { bytes: b.len() as u64, sha256: hex::encode(Sha256::digest(b)) }
    }
}

/// A writer that hashes what passes through it.
struct Sealing<'a> {
    out: &'a mut dyn Write,
    hash: Sha256,
}

impl Write for Sealing<'_> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.out.write(buf)?;
        self.hash.update(&buf[..n]);
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}

/// Writes `magic`, the postcard encoding of `value`, and the SHA-256 of both.
pub(super) fn write_sealed<T: Serialize>(w: &mut dyn Write, magic: &[u8; 8], value: &T) -> io::Result<()> {
    let mut sealing = Sealing { out: w, hash: Sha256::new() };
    sealing.write_all(magic)?;
    let mut sealing = postcard::to_io(value, sealing).map_err(io::Error::other)?;
    let digest = sealing.hash.finalize_reset();
    sealing.out.write_all(&digest)
}

/// Checks and strips the magic and the SHA-256 trailer of a sealed file: its contents.
pub(super) fn unseal<'a>(bytes: &'a [u8], magic: &[u8; 8]) -> Result<&'a [u8], String> {
    if bytes.len() < magic.len() + DIGEST {
        return Err(format!("{} bytes is too short to be complete", bytes.len()));
    }
    let (body, digest) = bytes.split_at(bytes.len() - DIGEST);
    if &body[..magic.len()] != magic {
        return Err("it does not start with the expected magic bytes".into());
    }
    if Sha256::digest(body).as_slice() != digest {
        return Err("its SHA-256 does not match (truncated or damaged)".into());
    }
    Ok(&body[magic.len()..])
}

/// Reads a sealed file's contents as `T`.
fn read_sealed<'a, T: Deserialize<'a>>(bytes: &'a [u8], magic: &[u8; 8]) -> Result<T, String> {
    postcard::from_bytes(unseal(bytes, magic)?).map_err(|e| format!("its contents do not decode: {e}"))
}

#[derive(Serialize, Deserialize)]
enum DiskSourceKind {
    Glb,
    Gltf,
    Multipart,
}

#[derive(Serialize, Deserialize)]
struct DiskPart<'a> {
    name: &'a str,
    #[serde(with = "serde_bytes")]
    bytes: &'a [u8],
}

/// `upload.bin`: the submission as it arrived.
#[derive(Serialize, Deserialize)]
struct DiskSource<'a> {
    kind: DiskSourceKind,
    file: &'a str,
    #[serde(borrow)]
    parts: Vec<DiskPart<'a>>,
    #[serde(with = "serde_bytes")]
    scene: &'a [u8],
}

pub(crate) fn write_source(w: &mut dyn Write, s: &Source) -> io::Result<()> {
    let kind = match s.kind {
        SourceKind::Glb => DiskSourceKind::Glb,
        SourceKind::Gltf => DiskSourceKind::Gltf,
        SourceKind::Multipart => DiskSourceKind::Multipart,
    };
    let parts = s.parts.iter().map(|(name, bytes)| DiskPart { name, bytes }).collect();
    write_sealed(w, UPLOAD_MAGIC, &DiskSource { kind, file: &s.file, parts, scene: &s.scene })
}

/// Reads `upload.bin`; the scene and parts are slices of `bytes`, not copies.
pub(crate) fn read_source(bytes: &Bytes) -> Result<Source, String> {
    let d: DiskSource<'_> = read_sealed(bytes, UPLOAD_MAGIC)?;
    let kind = match d.kind {
        DiskSourceKind::Glb => SourceKind::Glb,
        DiskSourceKind::Gltf => SourceKind::Gltf,
        DiskSourceKind::Multipart => SourceKind::Multipart,
    };
    let parts = d.parts.iter().map(|p| (p.name.to_owned(), bytes.slice_ref(p.bytes))).collect();
    Ok(Source { kind, file: d.file.to_owned(), scene: bytes.slice_ref(d.scene), parts })
}

/// `snapshot.bin`: a finished job's last snapshot.
#[derive(Serialize, Deserialize)]
struct DiskSnapshot {
    version: u64,
    shots: u64,
    unshot_fraction: f64,
    elapsed_ns: u64,
    elements: u64,
    stop: Option<String>,
    /// Emitted, shot, reflected, absorbed, escaped, unshot power, W.
    energy: [[f64; 3]; 6],
    ambient: [f64; 3],
    max_row_sum: f64,
    display: Vec<[f64; 3]>,
    radiosity: Vec<[f64; 3]>,
}

fn rgb([r, g, b]: [f64; 3]) -> Rgb {
    Rgb { r, g, b }
}

pub(crate) fn nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

pub(crate) fn stop_from_name(s: &str) -> Result<StopReason, String> {
    StopReason::parse(s).ok_or_else(|| format!("unknown stop reason {s:?}"))
}

pub(crate) fn write_snapshot(w: &mut dyn Write, s: &SnapshotValues) -> io::Result<()> {
    let e = &s.energy;
    let d = DiskSnapshot {
        version: s.version,
        shots: s.progress.shots,
        unshot_fraction: s.progress.unshot_fraction,
        elapsed_ns: nanos(s.progress.elapsed),
        elements: s.progress.elements as u64,
        stop: s.stop.map(|r| r.as_str().to_owned()),
        energy: [e.emitted, e.shot, e.reflected, e.absorbed, e.escaped, e.unshot].map(|p| p.0.to_array()),
        ambient: s.ambient.0.to_array(),
        max_row_sum: s.max_row_sum,
        display: s.display.iter().map(|c| c.to_array()).collect(),
        radiosity: s.radiosity.iter().map(|c| c.to_array()).collect(),
    };
    write_sealed(w, SNAPSHOT_MAGIC, &d)
}

pub(crate) fn read_snapshot(bytes: &[u8]) -> Result<SnapshotValues, String> {
    let d: DiskSnapshot = read_sealed(bytes, SNAPSHOT_MAGIC)?;
    let [emitted, shot, reflected, absorbed, escaped, unshot] = d.energy.map(|c| Power(rgb(c)));
    Ok(SnapshotValues {
        version: d.version,
        display: d.display.into_iter().map(|c| Radiosity(rgb(c))).collect(),
        radiosity: d.radiosity.into_iter().map(|c| Radiosity(rgb(c))).collect(),
        progress: Progress {
            shots: d.shots,
            unshot_fraction: d.unshot_fraction,
            elapsed: Duration::from_nanos(d.elapsed_ns),
            elements: usize::try_from(d.elements).map_err(|_| "element count out of range".to_string())?,
        },
        energy: Energy { emitted, shot, reflected, absorbed, escaped, unshot },
        ambient: Irradiance(rgb(d.ambient)),
        max_row_sum: d.max_row_sum,
        stop: d.stop.as_deref().map(stop_from_name).transpose()?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn snapshot() -> SnapshotValues {
        let c = |x: f64| Rgb { r: x, g: x * 2.0, b: x * 3.0 };
        SnapshotValues {
            version: 7,
            display: vec![Radiosity(c(1.0)), Radiosity(c(0.5))],
            radiosity: vec![Radiosity(c(0.25)), Radiosity(c(f64::MIN_POSITIVE))],
            progress: Progress {
                shots: 12,
                unshot_fraction: 0.003,
                elapsed: Duration::from_nanos(123_456_789),
                elements: 2,
            },
            energy: Energy {
                emitted: Power(c(9.0)),
                shot: Power(c(8.0)),
                reflected: Power(c(7.0)),
                absorbed: Power(c(6.0)),
                escaped: Power(c(5.0)),
                unshot: Power(c(4.0)),
            },
            ambient: Irradiance(c(0.125)),
            max_row_sum: 0.999,
            stop: Some(StopReason::Converged),
        }
    }

    #[test]
    fn sealed_files_round_trip_and_refuse_damage() {
        let s = snapshot();
        let mut bytes = Vec::new();
        write_snapshot(&mut bytes, &s).unwrap();
        let back = read_snapshot(&bytes).unwrap();
        assert_eq!(back.version, 7);
        assert_eq!(back.display, s.display);
        assert_eq!(back.radiosity, s.radiosity);
        assert_eq!(back.progress, s.progress);
        assert_eq!(back.energy, s.energy);
        assert_eq!((back.ambient, back.max_row_sum, back.stop), (s.ambient, s.max_row_sum, s.stop));
        assert!(read_snapshot(&bytes[..bytes.len() - 1]).is_err(), "truncated");
        let mut flipped = bytes.clone();
        flipped[20] ^= 1;
        assert!(read_snapshot(&flipped).unwrap_err().contains("SHA-256"));

        let src = Source {
            kind: SourceKind::Multipart,
            file: "s.gltf".into(),
            scene: Bytes::from_static(b"{}"),
            parts: vec![("a/b.bin".into(), Bytes::from_static(&[1, 2, 3]))],
        };
        let mut bytes = Vec::new();
        write_source(&mut bytes, &src).unwrap();
        let bytes = Bytes::from(bytes);
        let back = read_source(&bytes).unwrap();
        assert_eq!((back.kind, back.file.as_str(), &back.scene[..]), (SourceKind::Multipart, "s.gltf", &b"{}"[..]));
        assert_eq!(back.parts, src.parts);
        assert!(read_source(&bytes.slice(..10)).is_err());
    }
}

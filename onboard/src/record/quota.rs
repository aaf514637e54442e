//! The recordings' disk quota: oldest recordings deleted first, never the running one.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use super::{EXTENSION, RecordError};

/// The recordings (`*.mcap`) in `dir`, oldest first (modification time, then name), with their
/// sizes in bytes.
pub fn recordings_in(dir: &Path) -> Result<Vec<(PathBuf, u64)>, RecordError> {
    let io = |source| RecordError::Io {
        what: "listing",
        path: dir.to_owned(),
        source,
    };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let entry = entry.map_err(io)?;
        let path = entry.path();
        if path.extension().and_then(|e| e.to_str()) != Some(EXTENSION) {
            continue;
        }
        let Ok(meta) = entry.metadata() else {
            continue;
        };
        if !meta.is_file() {
            continue;
        }
        let modified = meta.modified().unwrap_or(SystemTime::UNIX_EPOCH);
        files.push((modified, path, meta.len()));
    }
    files.sort();
    Ok(files.into_iter().map(|(_, p, n)| (p, n)).collect())
}

/// Free space of the disk holding `dir`, bytes (`None` where it cannot be read).
pub fn free_bytes(dir: &Path) -> Option<u64> {
    #[cfg(target_os = "linux")]
    {
        let st = rustix::fs::statvfs(dir).ok()?;
        Some(st.f_bavail.saturating_mul(st.f_frsize))
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = dir;
        None
    }
}

/// Deletes recordings in `dir`, oldest first and never `running`, until they take at most
/// `quota_bytes` together (the running one included, at the size given with it: what its
/// writer has written, buffers included) and the disk has `min_free_bytes` free.
/// Returns how many were deleted; [`RecordError::NoRoom`] when that cannot be reached with
/// only `running` left.
pub fn enforce_quota(
    dir: &Path,
    running: Option<(&Path, u64)>,
    quota_bytes: u64,
    min_free_bytes: u64,
) -> Result<u64, RecordError> {
    let files = recordings_in(dir)?;
    let is_running = |p: &Path| running.is_some_and(|(r, _)| r == p);
    let mut total: u64 = files
        .iter()
        .filter(|(p, _)| !is_running(p))
        .map(|(_, n)| n)
        .sum::<u64>()
        + running.map_or(0, |(_, n)| n);
    let mut free = free_bytes(dir);
    let over = |total: u64, free: Option<u64>| {
        total > quota_bytes || free.is_some_and(|f| f < min_free_bytes)
    };
    let mut deleted = 0;
    for (path, size) in &files {
        if !over(total, free) {
            break;
        }
        if is_running(path) {
            continue;
        }
        std::fs::remove_file(path).map_err(|source| RecordError::Io {
            what: "deleting an old recording",
            path: path.clone(),
            source,
        })?;
        deleted += 1;
        total -= size;
        free = free_bytes(dir);
    }
    if over(total, free) {
        let why = if total > quota_bytes {
            format!(
                "the running recording takes {} MiB, over the quota of {} MiB",
                total >> 20,
                quota_bytes >> 20
            )
        } else {
            format!(
                "{} MiB free, under the minimum of {} MiB",
                free.unwrap_or(0) >> 20,
                min_free_bytes >> 20
            )
        };
        return Err(RecordError::NoRoom {
            dir: dir.to_owned(),
            why,
        });
    }
    Ok(deleted)
}

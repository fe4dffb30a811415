//! Output for crossroom's host programs, in one place: every file they write goes through
//! [`write_atomic`] (or [`write_atomic_with`] for writers that want a path), and every
//! result line through [`print`] / [`outln!`].
//!
//! A write is crash-consistent: the bytes go to a uniquely named temporary file in the
//! destination's directory (so two writers never share one), which is synced, renamed over
//! the destination, and the directory is synced so that the rename itself survives a power
//! cut. A reader sees the old file or the new one, never half of one; on any error the
//! temporary file is removed.

use std::io::{ErrorKind, Write};
use std::path::{Path, PathBuf};

/// A failed write, naming the file.
#[derive(Debug)]
pub struct WriteError {
    /// The destination.
    pub path: PathBuf,
    /// What the operating system said.
    pub source: std::io::Error,
}

impl std::fmt::Display for WriteError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "writing {}: {}", self.path.display(), self.source)
    }
}

impl std::error::Error for WriteError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.source)
    }
}

fn dir_of(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// Sync a directory, so that a rename into it is durable. Where directories cannot be
/// opened for syncing (not on Unix), this does nothing.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    #[cfg(unix)]
    std::fs::File::open(dir)?.sync_all()?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// Write `bytes` to `path` crash-consistently (see the crate docs). The directory must
/// exist.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    write_atomic_with(path, |tmp| std::fs::write(tmp, bytes))
}

/// [`write_atomic`] for a writer that wants a path (an image encoder, a plotting
/// backend): `write(tmp)` fills the temporary file, which then replaces `path`. The
/// temporary name ends in `path`'s extension, for writers that choose a format by it.
pub fn write_atomic_with<E: Into<Box<dyn std::error::Error + Send + Sync>>>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), WriteError> {
    let fail = |source: std::io::Error| WriteError { path: path.to_path_buf(), source };
    let dir = dir_of(path);
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    let ext = path.extension().map(|e| format!(".{}", e.to_string_lossy())).unwrap_or_default();
    // Dropped (and so deleted) on every early return.
    let tmp = tempfile::Builder::new()
        .prefix(&format!(".{name}."))
        .suffix(&format!(".tmp{ext}"))
        .tempfile_in(dir)
        .map_err(fail)?;
    write(tmp.path()).map_err(|e| fail(std::io::Error::other(e)))?;
    // The writer may have replaced the file behind the handle: sync what the path names.
    std::fs::OpenOptions::new().write(true).open(tmp.path()).and_then(|f| f.sync_all()).map_err(fail)?;
    tmp.persist(path).map_err(|e| fail(e.error))?;
    sync_dir(dir).map_err(fail)
}

/// How old a temporary of [`write_atomic`] must be before [`remove_stale_temporaries`]
/// takes it for a crashed writer's (a live writer renames its temporary within moments;
/// the largest files here, checkpoints and feature sets, take seconds).
pub const STALE_TEMPORARY: std::time::Duration = std::time::Duration::from_secs(600);

/// Whether `name` is one of [`write_atomic_with`]'s temporaries: `.NAME.XXXXXX.tmp[.EXT]`.
fn is_temporary(name: &str) -> bool {
    name.starts_with('.') && (name.ends_with(".tmp") || name.contains(".tmp."))
}

/// Remove the temporaries that writers killed mid-write (`kill -9`, a power cut) left in
/// `dir`, those untouched for at least `age` (a live writer's are younger); returns how many
/// went. A missing directory has none. Resuming steps call it on their output directories.
pub fn remove_stale_temporaries(dir: &Path, age: std::time::Duration) -> std::io::Result<usize> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(e),
    };
    let mut removed = 0;
    for e in entries {
        let e = e?;
        let stale = e
            .metadata()
            .ok()
            .filter(|m| m.is_file())
            .and_then(|m| m.modified().ok())
            .is_some_and(|t| t.elapsed().is_ok_and(|d| d >= age));
        if stale && is_temporary(&e.file_name().to_string_lossy()) {
            match std::fs::remove_file(e.path()) {
                Ok(()) => removed += 1,
                // Another sweeper got there first.
                Err(err) if err.kind() == ErrorKind::NotFound => {}
                Err(err) => return Err(err),
            }
        }
    }
    Ok(removed)
}

/// Read a file of at most `max` bytes: a larger one (or an endless one, `/dev/zero`) is an
/// error naming it, before it is read whole.
pub fn read_capped(path: &Path, max: u64) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let mut out = Vec::new();
    std::fs::File::open(path)?.take(max + 1).read_to_end(&mut out)?;
    if out.len() as u64 > max {
        return Err(std::io::Error::other(format!("{} is larger than {max} bytes", path.display())));
    }
    Ok(out)
}

/// Write `text` and a newline to standard output. A closed pipe is not an error: it only
/// means nobody reads the rest (`crossroom-sitl spec --room rc2:3 | head`), where
/// `println!` would panic; any other write error is returned.
pub fn print(text: &str) -> std::io::Result<()> {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.write_all(b"\n")).and_then(|()| out.flush()) {
        Err(e) if e.kind() == ErrorKind::BrokenPipe => Ok(()),
        r => r,
    }
}

/// `println!` through [`print`]: formats its arguments and returns [`print`]'s result, so a
/// closed pipe stops the output quietly instead of panicking.
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {
        $crate::print(&::std::format!($($arg)*))
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    fn leftovers(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .map(|r| r.filter_map(|e| e.ok()).map(|e| e.file_name().to_string_lossy().to_string()).collect())
            .unwrap_or_default();
        v.sort();
        v
    }

    #[test]
    fn the_temporaries_a_crashed_writer_left_are_swept_and_nothing_else() -> Result<(), Box<dyn std::error::Error>> {
        let d = tempfile::tempdir()?;
        for name in [
            ".model.onnx.a1B2c3.tmp.onnx",
            ".history.csv.Zz9yX8.tmp.csv",
            ".state.json.q1w2e3.tmp",
            "kept.tmp",
            ".hidden",
        ] {
            std::fs::write(d.path().join(name), b"x")?;
        }
        write_atomic(&d.path().join("model.onnx"), b"new")?;
        // Everything is younger than the default age: a live writer's temporary is kept.
        assert_eq!(remove_stale_temporaries(d.path(), STALE_TEMPORARY)?, 0);
        assert_eq!(remove_stale_temporaries(d.path(), std::time::Duration::ZERO)?, 3);
        assert_eq!(leftovers(d.path()), [".hidden", "kept.tmp", "model.onnx"]);
        assert_eq!(remove_stale_temporaries(&d.path().join("missing"), std::time::Duration::ZERO)?, 0);
        Ok(())
    }

    #[test]
    fn a_write_replaces_the_file_and_leaves_no_temporary() -> Result<(), Box<dyn std::error::Error>> {
        let d = tempfile::tempdir()?;
        let p = d.path().join("a.csv");
        write_atomic(&p, b"one")?;
        write_atomic(&p, b"two")?;
        assert_eq!(std::fs::read(&p)?, b"two");
        assert_eq!(leftovers(d.path()), ["a.csv"]);
        Ok(())
    }

    #[test]
    fn a_failed_writer_keeps_the_old_file_and_removes_its_temporary() -> Result<(), Box<dyn std::error::Error>> {
        let d = tempfile::tempdir()?;
        let p = d.path().join("fig.png");
        write_atomic(&p, b"old")?;
        let r = write_atomic_with(&p, |tmp| {
            assert!(tmp.to_string_lossy().ends_with(".tmp.png"), "{}", tmp.display());
            std::fs::write(tmp, b"half")?;
            Err::<(), _>(std::io::Error::other("encoder failed"))
        });
        let e = r.err().ok_or("the failed writer was not reported")?;
        assert!(e.to_string().contains("fig.png") && e.to_string().contains("encoder failed"), "{e}");
        assert_eq!(std::fs::read(&p)?, b"old");
        assert_eq!(leftovers(d.path()), ["fig.png"]);
        Ok(())
    }

    #[test]
    fn an_endless_file_is_refused_at_the_cap() -> Result<(), Box<dyn std::error::Error>> {
        let e = read_capped(Path::new("/dev/zero"), 1 << 20).err().ok_or("/dev/zero was read")?;
        assert!(e.to_string().contains("/dev/zero") && e.to_string().contains("larger than"), "{e}");
        let d = tempfile::tempdir()?;
        let p = d.path().join("small");
        std::fs::write(&p, b"12345")?;
        assert_eq!(read_capped(&p, 5)?, b"12345");
        assert!(read_capped(&p, 4).is_err());
        Ok(())
    }

    #[test]
    fn a_missing_directory_is_an_error_naming_the_file() {
        let e = write_atomic(Path::new("/nonexistent-crossroom-dir/x.json"), b"{}").err();
        assert!(e.is_some_and(|e| e.to_string().contains("/nonexistent-crossroom-dir/x.json")));
    }
}

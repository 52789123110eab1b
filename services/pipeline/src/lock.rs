//! Ownership of a prefix: the run that holds its lock owns the prefix's bus for the run's whole
//! life. `up` takes the lock before it checks or starts anything and hands it to the supervisor
//! it starts (the supervisor inherits the open file, and with it the lock), so two `up`s,
//! however close together, cannot both pass: a lock, not a look.
//!
//! The lock is an `flock` on `/tmp/echoloc-<uid>/locks/<prefix>.lock`, which names its owner
//! (run directory, config, pid) so that a refused `up` can say whose run is in the way. The
//! kernel releases it when its holder dies, however it dies; the file itself stays (removing a
//! lock file races with the next taker).

use crate::PipelineError;
use std::fs::File;
use std::io::{Read, Seek, Write};
use std::os::fd::{AsRawFd, FromRawFd, RawFd};
use std::path::{Path, PathBuf};

/// Who holds a prefix.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Owner {
    /// The run directory of the config that holds it.
    pub run_dir: PathBuf,
    /// That config.
    pub config: PathBuf,
    /// The holding process (the supervisor, or `up` before it).
    pub pid: u32,
}

/// A held prefix lock; released when dropped (or when its process dies).
#[derive(Debug)]
pub struct PrefixLock {
    file: File,
    path: PathBuf,
}

/// The directory of the lock files: `/tmp/echoloc-<uid>/locks`, made `0700`.
pub fn lock_dir() -> Result<PathBuf, PipelineError> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt};
    let uid = nix::unistd::getuid().as_raw();
    let base = std::env::temp_dir().join(format!("echoloc-{uid}"));
    let dir = base.join("locks");
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(&dir)
        .map_err(|source| PipelineError::Io {
            path: dir.clone(),
            source,
        })?;
    let meta = std::fs::metadata(&base).map_err(|source| PipelineError::Io {
        path: base.clone(),
        source,
    })?;
    if meta.uid() != uid {
        return Err(PipelineError::Run(format!(
            "{} belongs to uid {}, not to this user ({uid}): refusing to keep locks there",
            base.display(),
            meta.uid()
        )));
    }
    Ok(dir)
}

/// The lock file of `prefix`.
pub fn lock_path(prefix: &str) -> Result<PathBuf, PipelineError> {
    Ok(lock_dir()?.join(format!("{prefix}.lock")))
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PipelineError + '_ {
    move |source| PipelineError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The owner the lock file of `prefix` names (the last one, if nobody holds it now).
pub fn owner(prefix: &str) -> Option<Owner> {
    let text = std::fs::read_to_string(lock_path(prefix).ok()?).ok()?;
    serde_json::from_str(&text).ok()
}

impl PrefixLock {
    /// Takes the lock of `prefix` for `owner`, without waiting. `Ok(None)`: someone else holds
    /// it (see [`owner`]).
    pub fn try_acquire(prefix: &str, owner: &Owner) -> Result<Option<PrefixLock>, PipelineError> {
        use std::os::unix::fs::OpenOptionsExt;
        let path = lock_path(prefix)?;
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .open(&path)
            .map_err(io(&path))?;
        if !echoloc_schemas::shm::try_lock(&file).map_err(io(&path))? {
            return Ok(None);
        }
        let lock = PrefixLock { file, path };
        lock.set_owner(owner)?;
        Ok(Some(lock))
    }

    /// Rewrites the owner the file names (the supervisor, once it runs).
    pub fn set_owner(&self, owner: &Owner) -> Result<(), PipelineError> {
        let mut f = &self.file;
        let text = serde_json::to_string(owner).expect("an owner serialises");
        f.set_len(0).map_err(io(&self.path))?;
        f.rewind().map_err(io(&self.path))?;
        f.write_all(text.as_bytes()).map_err(io(&self.path))?;
        Ok(())
    }

    /// The owner the file names now.
    pub fn owner(&self) -> Option<Owner> {
        let mut f = &self.file;
        let mut text = String::new();
        f.rewind().ok()?;
        f.read_to_string(&mut text).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// The descriptor, for a child that inherits the lock (see [`PrefixLock::inheritable`]).
    pub fn fd(&self) -> RawFd {
        self.file.as_raw_fd()
    }

    /// Lets a child started next inherit the descriptor (and so the lock).
    pub fn inheritable(&self, yes: bool) -> Result<(), PipelineError> {
        set_cloexec(&self.file, !yes).map_err(io(&self.path))
    }

    /// The lock a parent handed down as descriptor `fd`. The descriptor is made
    /// close-on-exec again, so that the services started later do not hold it.
    ///
    /// # Safety
    /// `fd` must be an open descriptor of the lock file that this process owns and nothing
    /// else closes (the `--lock-fd` the supervisor is given).
    pub unsafe fn from_inherited(fd: RawFd, prefix: &str) -> Result<PrefixLock, PipelineError> {
        let path = lock_path(prefix)?;
        // SAFETY: by the caller's contract the descriptor is ours alone.
        let file = unsafe { File::from_raw_fd(fd) };
        set_cloexec(&file, true).map_err(io(&path))?;
        Ok(PrefixLock { file, path })
    }
}

fn set_cloexec(file: &File, on: bool) -> std::io::Result<()> {
    use nix::fcntl::{fcntl, FcntlArg, FdFlag};
    let mut flags = FdFlag::from_bits_retain(fcntl(file, FcntlArg::F_GETFD)?);
    flags.set(FdFlag::FD_CLOEXEC, on);
    fcntl(file, FcntlArg::F_SETFD(flags))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_prefix_is_refused_and_names_its_owner_until_released() {
        let prefix = format!("locktest{}", std::process::id());
        let a = Owner {
            run_dir: "/checkouts/a/run/sim".into(),
            config: "/checkouts/a/deploy/sim.toml".into(),
            pid: 11,
        };
        let b = Owner {
            run_dir: "/checkouts/b/run/sim".into(),
            config: "/checkouts/b/deploy/sim.toml".into(),
            pid: 12,
        };
        let held = PrefixLock::try_acquire(&prefix, &a).unwrap().unwrap();
        assert!(PrefixLock::try_acquire(&prefix, &b).unwrap().is_none());
        assert_eq!(owner(&prefix), Some(a.clone()));
        drop(held);
        let again = PrefixLock::try_acquire(&prefix, &b).unwrap().unwrap();
        assert_eq!(again.owner(), Some(b));
        let _ = std::fs::remove_file(lock_path(&prefix).unwrap());
    }
}

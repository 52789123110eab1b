//! Files mapped into memory that outlive the process that writes them: what a stage commits to
//! one is in the kernel's page cache the moment the store retires, so a `kill -9` one
//! instruction later loses nothing of it. [`crate::progress`] and the recorder's journal are
//! built on this; nothing else in echoloc maps memory.
//!
//! The files live in `/dev/shm` (tmpfs: a page costs memory only once touched, so a large,
//! mostly unused capacity is free), are created `0600` (readable and writable by their user
//! only), and are named after the run's iceoryx2 prefix so that whatever removes the run's
//! shared memory removes them too.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::ptr::NonNull;
use std::sync::atomic::AtomicU64;

/// The directory of POSIX shared memory on Linux, where iceoryx2 keeps its segments too.
pub const SHM_DIR: &str = "/dev/shm";

/// The path of a shared-memory file of the run with iceoryx2 prefix `iox_prefix`:
/// `/dev/shm/<iox_prefix>echoloc.<name>`. iceoryx2's own files continue the prefix with a hex
/// digit, and `echoloc` does not, so the two never clash.
pub fn path(iox_prefix: &str, name: &str) -> PathBuf {
    Path::new(SHM_DIR).join(format!("{iox_prefix}echoloc.{name}"))
}

/// Makes the prefix's iceoryx2 global management segments (`<prefix>…global_mgmt`: the node
/// counter) readable and writable by this user only, as the rest of a run's shared memory is.
/// iceoryx2 creates them for every user of the machine, so that any user's process could
/// corrupt the count another user's run names its nodes by. A segment of another user (a run
/// that is not ours) is left as it is; what cannot be changed is logged, not fatal.
pub fn restrict_global_mgmt(iox_prefix: &str) {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return;
    };
    // SAFETY: geteuid has no preconditions and cannot fail.
    let me = unsafe { libc::geteuid() };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if !(name.starts_with(iox_prefix) && name.ends_with(".global_mgmt")) {
            continue;
        }
        let path = entry.path();
        let Ok(meta) = std::fs::metadata(&path) else {
            continue;
        };
        if meta.uid() != me || meta.permissions().mode() & 0o077 == 0 {
            continue;
        }
        if let Err(e) = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)) {
            tracing::warn!("{}: cannot make it this user's only: {e}", path.display());
        }
    }
}

/// A file of `len` bytes mapped shared and writable.
pub struct MappedFile {
    path: PathBuf,
    file: File,
    ptr: NonNull<u8>,
    len: usize,
}

// SAFETY: the mapping is plain memory owned by this value; every access goes through methods
// that are atomic or copy under `&mut self`, so moving it to another thread is sound.
unsafe impl Send for MappedFile {}

impl std::fmt::Debug for MappedFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "MappedFile({}, {} bytes)", self.path.display(), self.len)
    }
}

impl MappedFile {
    /// Opens or creates (`0600`) the file, makes it at least `len` bytes (new bytes are zero)
    /// and maps it. `writable`: false maps it read-only (a reader such as the supervisor).
    pub fn open(path: &Path, len: usize, writable: bool) -> std::io::Result<MappedFile> {
        use std::os::unix::fs::OpenOptionsExt;
        let file = if writable {
            std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .mode(0o600)
                .open(path)?
        } else {
            File::open(path)?
        };
        let have = file.metadata()?.len() as usize;
        let len = if writable {
            if have < len {
                file.set_len(len as u64)?;
            }
            len.max(have)
        } else {
            if have < len {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    format!("{}: {have} bytes, expected at least {len}", path.display()),
                ));
            }
            have
        };
        if len == 0 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("{}: cannot map an empty file", path.display()),
            ));
        }
        let prot = if writable {
            libc::PROT_READ | libc::PROT_WRITE
        } else {
            libc::PROT_READ
        };
        use std::os::fd::AsRawFd;
        // SAFETY: mmap of an open descriptor with a length the file has; the result is checked
        // against MAP_FAILED before use, and unmapped exactly once in Drop.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                prot,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        Ok(MappedFile {
            path: path.to_path_buf(),
            file,
            ptr: NonNull::new(ptr as *mut u8).expect("mmap does not return null on success"),
            len,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The open file (to lock it).
    pub fn file(&self) -> &File {
        &self.file
    }

    /// The mapped length, bytes.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the mapping is empty (never: [`MappedFile::open`] refuses that).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The 8-byte word at `offset` as an atomic. Panics if `offset` is not 8-aligned or
    /// outside the mapping (offsets are the callers' layout constants, not input).
    pub fn word(&self, offset: usize) -> &AtomicU64 {
        assert!(
            offset.is_multiple_of(8) && offset + 8 <= self.len,
            "word at {offset} outside {} bytes",
            self.len
        );
        // SAFETY: in bounds and 8-aligned (the mapping is page-aligned); AtomicU64 has the
        // size and alignment of u64, and every process touches these words only atomically.
        unsafe { AtomicU64::from_ptr(self.ptr.as_ptr().add(offset) as *mut u64) }
    }

    /// Copies `bytes` into the mapping at `offset`. Panics if out of bounds.
    pub fn write(&mut self, offset: usize, bytes: &[u8]) {
        assert!(
            offset + bytes.len() <= self.len,
            "write past the end of {}",
            self.path.display()
        );
        // SAFETY: in bounds; `&mut self` means this process has no other access in flight;
        // byte regions (unlike words) have a single writer by protocol and are read by another
        // process only after that writer is gone (see the users' docs).
        unsafe {
            std::ptr::copy_nonoverlapping(
                bytes.as_ptr(),
                self.ptr.as_ptr().add(offset),
                bytes.len(),
            )
        }
    }

    /// Copies `out.len()` bytes from the mapping at `offset` into `out`. Panics if out of
    /// bounds.
    pub fn read(&self, offset: usize, out: &mut [u8]) {
        assert!(
            offset + out.len() <= self.len,
            "read past the end of {}",
            self.path.display()
        );
        // SAFETY: in bounds; a copy into our own buffer (see `write` for who writes bytes).
        unsafe {
            std::ptr::copy_nonoverlapping(
                self.ptr.as_ptr().add(offset),
                out.as_mut_ptr(),
                out.len(),
            )
        }
    }

    /// Takes the file's exclusive lock without waiting; `false` if another open file holds it.
    /// The lock goes with this value (closing the file releases it, also on `kill -9`).
    pub fn try_lock(&self) -> std::io::Result<bool> {
        try_lock(&self.file)
    }
}

impl Drop for MappedFile {
    fn drop(&mut self) {
        // SAFETY: the mapping made in `open`, unmapped once; no reference into it outlives
        // `self` (every accessor borrows `self`).
        unsafe { libc::munmap(self.ptr.as_ptr() as *mut libc::c_void, self.len) };
    }
}

/// `flock(LOCK_EX | LOCK_NB)`: `Ok(true)` if taken, `Ok(false)` if someone else holds it.
pub fn try_lock(file: &File) -> std::io::Result<bool> {
    use std::os::fd::AsRawFd;
    // SAFETY: flock on an open descriptor has no memory effects.
    let r = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if r == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(e)
    }
}

/// Eight random bytes from the kernel, for identities that must differ between runs.
pub fn random_u64() -> u64 {
    use std::io::Read;
    let mut b = [0u8; 8];
    if std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut b))
        .is_err()
    {
        // No /dev/urandom: time and pid still differ between runs.
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        return fnv1a(&[t.to_le_bytes(), (std::process::id() as u64).to_le_bytes()].concat());
    }
    u64::from_le_bytes(b)
}

/// FNV-1a, 64 bit: a hash that is the same in every build (settings fingerprints are compared
/// across restarts, possibly of a rebuilt binary).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    fnv1a_with(0xcbf2_9ce4_8422_2325, bytes)
}

/// FNV-1a continued from `h` (a hash of several pieces).
pub fn fnv1a_with(mut h: u64, bytes: &[u8]) -> u64 {
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// Now, ns since the Unix epoch.
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::Ordering;

    #[test]
    fn what_is_written_is_in_the_file_and_survives_the_mapping() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m");
        {
            let mut m = MappedFile::open(&p, 4096, true).unwrap();
            m.word(8).store(0xdead_beef, Ordering::Release);
            m.write(100, b"hello");
        }
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(
            std::fs::metadata(&p).unwrap().permissions().mode() & 0o777,
            0o600
        );
        let m = MappedFile::open(&p, 4096, false).unwrap();
        assert_eq!(m.word(8).load(Ordering::Acquire), 0xdead_beef);
        let mut b = [0u8; 5];
        m.read(100, &mut b);
        assert_eq!(&b, b"hello");
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[100..105], b"hello");
    }

    #[test]
    fn a_lock_is_exclusive_between_open_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("l");
        let a = MappedFile::open(&p, 64, true).unwrap();
        let b = MappedFile::open(&p, 64, true).unwrap();
        assert!(a.try_lock().unwrap());
        assert!(!b.try_lock().unwrap());
        drop(a);
        assert!(b.try_lock().unwrap());
    }

    #[test]
    fn a_reader_refuses_a_file_shorter_than_its_layout() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("short");
        std::fs::write(&p, [0u8; 10]).unwrap();
        let e = MappedFile::open(&p, 64, false).unwrap_err();
        assert!(e.to_string().contains("expected at least 64"), "{e}");
    }

    #[test]
    fn fnv1a_is_the_reference_function() {
        assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_ne!(random_u64(), random_u64());
    }
}

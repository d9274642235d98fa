//! Where a cache keeps its files.
//!
//! [`crate::cache::Cache`] decides what to keep and checks everything it reads; a [`Store`]
//! only keeps bytes under names relative to its root, the same names on every store
//! (`artifacts/ab/<hash>.arrow`, `stages/ab/<key>.json`, `runs/<pipeline>-<file>/…`). Two
//! implement it: [`Folder`], the local cache folder, and [`crate::remote::Remote`], the
//! shared tier on S3 or a folder several machines see.
//!
//! What only a local folder can give stays on [`Folder`]: locks (S3 has none, so the
//! remote's `gc` relies on a grace period instead), and real paths for what other programs
//! read or write (artifacts that `show --path` names, checkpoint folders handed to stages,
//! Slurm's job logs, reports).

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use crate::cache::CacheError;

/// Bytes under names. Names come from the cache's own naming functions, never from data
/// read back, so they cannot leave the store's root.
pub trait Store: Send + Sync {
    /// Where it is, for messages: a folder or a URL.
    fn location(&self) -> &str;
    /// The object `name`, or `None` if there is none.
    fn get(&self, name: &str) -> Result<Option<Vec<u8>>, CacheError>;
    /// The size of object `name`, or `None` if there is none.
    fn size(&self, name: &str) -> Result<Option<u64>, CacheError>;
    /// Writes `bytes` as `name` unless an object of that name exists; whether it wrote.
    fn put_if_absent(&self, name: &str, bytes: &[u8]) -> Result<bool, CacheError>;
    /// Writes `bytes` as `name`, replacing what is there; never seen half-written.
    fn put(&self, name: &str, bytes: &[u8]) -> Result<(), CacheError>;
    /// Removes object `name`; removing one that is not there is not an error.
    fn delete(&self, name: &str) -> Result<(), CacheError>;
    /// Every object under folder `dir` (e.g. `stages`), at any depth, sorted by name.
    fn list(&self, dir: &str) -> Result<Vec<Listed>, CacheError>;
}

/// One object of a listing.
#[derive(Debug, Clone)]
pub struct Listed {
    /// Its name under the store's root (e.g. `stages/ab/<key>.json`).
    pub name: String,
    pub bytes: u64,
    pub modified: SystemTime,
}

/// The local cache folder. Every write goes to `tmp/`, is fsynced, then renamed into
/// place, so a crash leaves either the old file or the new one; walks never follow a
/// symbolic link (a link is listed as a file: removing it removes the link).
pub struct Folder {
    root: PathBuf,
    location: String,
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(io::Error) -> CacheError + '_ {
    move |source| CacheError::Io {
        path: path.display().to_string(),
        source,
    }
}

impl Folder {
    pub fn new(root: &Path) -> Folder {
        Folder {
            root: root.to_path_buf(),
            location: root.display().to_string(),
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The file that holds object `name`.
    pub fn path(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }

    /// The name of the file at `path`, which must be inside this folder.
    pub fn name_of(&self, path: &Path) -> String {
        path.strip_prefix(&self.root)
            .expect("the path is in the cache")
            .to_string_lossy()
            .replace('\\', "/")
    }

    fn lock_file(&self, name: &str) -> Result<File, CacheError> {
        let path = self.path(name);
        OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(io_err(&path))
    }

    /// A shared lock on the file `name`, held until the file is dropped.
    pub fn lock_shared(&self, name: &str) -> Result<File, CacheError> {
        let file = self.lock_file(name)?;
        file.lock_shared().map_err(io_err(&self.path(name)))?;
        Ok(file)
    }

    /// An exclusive lock on `name` if no one holds one, else `None`.
    pub fn try_lock(&self, name: &str) -> Result<Option<File>, CacheError> {
        let file = self.lock_file(name)?;
        Ok(file.try_lock().is_ok().then_some(file))
    }

    /// An exclusive lock on `name`, waiting for it.
    pub fn lock(&self, name: &str) -> Result<File, CacheError> {
        let file = self.lock_file(name)?;
        file.lock().map_err(io_err(&self.path(name)))?;
        Ok(file)
    }

    /// Writes `name` whole (through `tmp/` and a rename) but does not wait for the disk:
    /// for files whose loss costs only time, such as the no-op memos. A crash can leave
    /// one empty or cut short, which reads as no memo.
    pub fn put_unsynced(&self, name: &str, bytes: &[u8]) -> Result<(), CacheError> {
        self.write_whole(name, bytes, false)
    }

    /// Writes `name` through an exclusively created temporary file (two processes cannot
    /// share one, and it is removed if the write fails) and a rename; `durable` waits for
    /// the disk to hold the bytes, the rename and any new folder.
    fn write_whole(&self, name: &str, bytes: &[u8], durable: bool) -> Result<(), CacheError> {
        let path = self.path(name);
        let dir = path.parent().expect("cache paths have a parent");
        if !dir.is_dir() {
            fs::create_dir_all(dir).map_err(io_err(dir))?;
            if let Some(parent) = dir.parent().filter(|_| durable) {
                sync_dir(parent);
            }
        }
        let tmp = self.root.join("tmp");
        let mut temp = tempfile::Builder::new()
            .suffix(".tmp")
            .tempfile_in(&tmp)
            .map_err(io_err(&tmp))?;
        temp.write_all(bytes)
            .and_then(|_| {
                if durable {
                    temp.as_file().sync_all()
                } else {
                    Ok(())
                }
            })
            .map_err(io_err(temp.path()))?;
        temp.persist(&path).map_err(|e| CacheError::Io {
            path: path.display().to_string(),
            source: e.error,
        })?;
        if durable {
            sync_dir(dir);
        }
        Ok(())
    }

    /// The entries directly in folder `dir` (file or folder names), for folders that hold
    /// folders (checkpoints).
    pub fn entries(&self, dir: &str) -> Vec<String> {
        let mut names: Vec<String> = fs::read_dir(self.path(dir))
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    /// Removes a file, a link (never what it points at) or a folder with all it holds.
    pub fn remove_tree(&self, name: &str) -> Result<(), CacheError> {
        let path = self.path(name);
        let is_dir = fs::symlink_metadata(&path).is_ok_and(|m| m.is_dir());
        let removed = if is_dir {
            fs::remove_dir_all(&path)
        } else {
            fs::remove_file(&path)
        };
        match removed {
            Err(e) if e.kind() != io::ErrorKind::NotFound => Err(io_err(&path)(e)),
            _ => Ok(()),
        }
    }
}

impl Store for Folder {
    fn location(&self) -> &str {
        &self.location
    }

    fn get(&self, name: &str) -> Result<Option<Vec<u8>>, CacheError> {
        let path = self.path(name);
        match fs::read(&path) {
            Ok(bytes) => Ok(Some(bytes)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io_err(&path)(e)),
        }
    }

    fn size(&self, name: &str) -> Result<Option<u64>, CacheError> {
        let path = self.path(name);
        match fs::metadata(&path) {
            Ok(m) => Ok(Some(m.len())),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io_err(&path)(e)),
        }
    }

    fn put_if_absent(&self, name: &str, bytes: &[u8]) -> Result<bool, CacheError> {
        if self.path(name).exists() {
            return Ok(false);
        }
        // Two writers of one name write the same content-addressed bytes, and the rename
        // is atomic: whichever lands last, the file is whole.
        self.put(name, bytes)?;
        Ok(true)
    }

    fn put(&self, name: &str, bytes: &[u8]) -> Result<(), CacheError> {
        self.write_whole(name, bytes, true)
    }

    fn delete(&self, name: &str) -> Result<(), CacheError> {
        let path = self.path(name);
        match fs::remove_file(&path) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => Err(io_err(&path)(e)),
            _ => Ok(()),
        }
    }

    fn list(&self, dir: &str) -> Result<Vec<Listed>, CacheError> {
        let mut out = Vec::new();
        let mut stack = vec![self.path(dir)];
        while let Some(d) = stack.pop() {
            if fs::symlink_metadata(&d).is_ok_and(|m| m.file_type().is_symlink()) {
                continue;
            }
            for entry in fs::read_dir(&d).into_iter().flatten().flatten() {
                let path = entry.path();
                match entry.file_type() {
                    Ok(t) if t.is_dir() => stack.push(path),
                    _ => {
                        let meta = fs::symlink_metadata(&path).ok();
                        out.push(Listed {
                            name: self.name_of(&path),
                            bytes: meta.as_ref().map_or(0, |m| m.len()),
                            modified: meta
                                .and_then(|m| m.modified().ok())
                                .unwrap_or(SystemTime::UNIX_EPOCH),
                        });
                    }
                }
            }
        }
        out.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(out)
    }
}

fn sync_dir(dir: &Path) {
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::remote::Remote;

    /// The contract both stores keep, checked on each.
    fn keeps_the_contract(store: &dyn Store) {
        assert_eq!(store.get("stages/ab/x.json").unwrap(), None);
        assert_eq!(store.size("stages/ab/x.json").unwrap(), None);
        assert!(store.put_if_absent("stages/ab/x.json", b"one").unwrap());
        assert!(!store.put_if_absent("stages/ab/x.json", b"two").unwrap());
        assert_eq!(store.get("stages/ab/x.json").unwrap().unwrap(), b"one");
        store.put("stages/cd/y.json", b"three").unwrap();
        store.put("stages/cd/y.json", b"four").unwrap();
        assert_eq!(store.size("stages/cd/y.json").unwrap(), Some(4));
        let names: Vec<_> = store
            .list("stages")
            .unwrap()
            .into_iter()
            .map(|l| l.name)
            .collect();
        assert_eq!(names, ["stages/ab/x.json", "stages/cd/y.json"]);
        assert!(store.list("artifacts").unwrap().is_empty());
        store.delete("stages/ab/x.json").unwrap();
        store.delete("stages/ab/x.json").unwrap();
        assert_eq!(store.size("stages/ab/x.json").unwrap(), None);
    }

    #[test]
    fn the_local_folder_and_a_remote_keep_the_same_contract() {
        let dir = tempfile::tempdir().unwrap();
        let local = dir.path().join("local");
        fs::create_dir_all(local.join("tmp")).unwrap();
        keeps_the_contract(&Folder::new(&local));
        keeps_the_contract(&Remote::open(dir.path().join("remote").to_str().unwrap()).unwrap());
    }

    #[test]
    fn a_listing_does_not_follow_links_out_of_the_folder() {
        let dir = tempfile::tempdir().unwrap();
        let outside = dir.path().join("outside");
        fs::create_dir_all(&outside).unwrap();
        fs::write(outside.join("secret.json"), "x").unwrap();
        let local = dir.path().join("local");
        fs::create_dir_all(local.join("stages")).unwrap();
        std::os::unix::fs::symlink(&outside, local.join("stages").join("ab")).unwrap();
        let names: Vec<_> = (Folder::new(&local).list("stages").unwrap())
            .into_iter()
            .map(|l| l.name)
            .collect();
        assert_eq!(
            names,
            ["stages/ab"],
            "the link is listed, not what it points to"
        );
    }
}

//! Content hashes of the files stages read from outside the cache, memoized by what `stat`
//! says of them, as git's index does: a folder of 27,000 AffordPose files is hashed once,
//! then only stat'ed on every `run`, `status` and `show`.
//!
//! An entry is trusted while the file's size, modification and change times, inode and
//! device are unchanged. A file written in the same instant as it was hashed could change
//! again without its times moving ("racy git"), so a file modified less than
//! [`RACY_SECONDS`] before it was hashed is not memoized. The index is only ever a shortcut:
//! an unreadable or corrupt one is ignored, and losing it costs one full hash.

use std::collections::BTreeMap;
use std::fs::Metadata;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

const RACY_SECONDS: i128 = 2;

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub(crate) struct Stat {
    size: u64,
    modified_ns: i128,
    changed_ns: i128,
    inode: u64,
    device: u64,
}

impl Stat {
    /// What `stat` says of `path`, following links.
    pub(crate) fn of_path(path: &Path) -> std::io::Result<Stat> {
        Ok(Stat::of(&std::fs::metadata(path)?))
    }

    /// Whether the file was last changed long enough before `now` that a change to come
    /// would move its times (see the module's "racy git").
    pub(crate) fn settled_at(&self, now: SystemTime) -> bool {
        let now = nanos(now).unwrap_or(0);
        now - self.modified_ns.max(self.changed_ns) > RACY_SECONDS * 1_000_000_000
    }

    /// Feeds every field to `hasher`, so that a list of stats can be kept as one digest.
    pub(crate) fn hash_into(&self, hasher: &mut blake3::Hasher) {
        hasher.update(&self.size.to_le_bytes());
        hasher.update(&self.modified_ns.to_le_bytes());
        hasher.update(&self.changed_ns.to_le_bytes());
        hasher.update(&self.inode.to_le_bytes());
        hasher.update(&self.device.to_le_bytes());
    }

    fn of(meta: &Metadata) -> Stat {
        #[cfg(unix)]
        {
            use std::os::unix::fs::MetadataExt;
            let ns = |s: i64, n: i64| s as i128 * 1_000_000_000 + n as i128;
            Stat {
                size: meta.len(),
                modified_ns: ns(meta.mtime(), meta.mtime_nsec()),
                changed_ns: ns(meta.ctime(), meta.ctime_nsec()),
                inode: meta.ino(),
                device: meta.dev(),
            }
        }
        #[cfg(not(unix))]
        {
            let modified = meta.modified().ok().and_then(|t| nanos(t));
            Stat {
                size: meta.len(),
                modified_ns: modified.unwrap_or(-1),
                changed_ns: -1,
                inode: 0,
                device: 0,
            }
        }
    }
}

fn nanos(t: SystemTime) -> Option<i128> {
    t.duration_since(UNIX_EPOCH)
        .ok()
        .map(|d| d.as_nanos() as i128)
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Entry {
    stat: Stat,
    blake3: String,
}

/// The memo of one cache, loaded on first use and written back by [`FileIndex::save`].
pub struct FileIndex {
    path: PathBuf,
    memo: Mutex<Memo>,
}

#[derive(Default)]
struct Memo {
    /// Loaded on first use.
    entries: Option<BTreeMap<PathBuf, Entry>>,
    /// Whether it learned something since it was loaded or saved.
    changed: bool,
}

impl Memo {
    fn entries(&mut self, path: &Path) -> &mut BTreeMap<PathBuf, Entry> {
        self.entries.get_or_insert_with(|| load(path))
    }
}

impl FileIndex {
    pub fn new(path: PathBuf) -> FileIndex {
        FileIndex {
            path,
            memo: Mutex::new(Memo::default()),
        }
    }

    fn memo(&self) -> std::sync::MutexGuard<'_, Memo> {
        self.memo.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The blake3 hash (hex) of the contents of `file`, from the memo when its stat is
    /// unchanged.
    pub fn hash(&self, file: &Path) -> std::io::Result<String> {
        let stat = Stat::of(&std::fs::metadata(file)?);
        let key = std::path::absolute(file)?;
        if let Some(entry) = self.memo().entries(&self.path).get(&key)
            && entry.stat == stat
        {
            return Ok(entry.blake3.clone());
        }
        let hashed_at = SystemTime::now();
        let blake3 = blake3::hash(&std::fs::read(file)?).to_hex().to_string();
        // The file may have changed while it was read; trust only a stat taken after.
        let after = Stat::of(&std::fs::metadata(file)?);
        if after == stat && after.settled_at(hashed_at) {
            let mut memo = self.memo();
            let entry = Entry {
                stat,
                blake3: blake3.clone(),
            };
            memo.entries(&self.path).insert(key, entry);
            memo.changed = true;
        }
        Ok(blake3)
    }

    /// Writes the memo back if it learned anything, through `write` (the cache's atomic
    /// write). Files that no longer exist are dropped from it.
    pub fn save(&self, write: impl FnOnce(&Path, &[u8]) -> std::io::Result<()>) {
        let mut memo = self.memo();
        if !memo.changed {
            return;
        }
        let entries = memo.entries(&self.path);
        entries.retain(|path, _| path.exists());
        let bytes = serde_json::to_vec(&*entries).expect("the index serializes");
        if write(&self.path, &bytes).is_ok() {
            memo.changed = false;
        }
    }
}

fn load(path: &Path) -> BTreeMap<PathBuf, Entry> {
    std::fs::read(path)
        .ok()
        .and_then(|bytes| serde_json::from_slice(&bytes).ok())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_settled_file_is_hashed_once_and_a_change_is_seen() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("mesh.obj");
        std::fs::write(&file, "v 0 0 0\n").unwrap();
        // Past the racy window, as any file not written a moment ago is.
        std::thread::sleep(std::time::Duration::from_millis(
            RACY_SECONDS as u64 * 1000 + 100,
        ));
        let index = FileIndex::new(dir.path().join("index.json"));
        let first = index.hash(&file).unwrap();
        assert_eq!(first, blake3::hash(b"v 0 0 0\n").to_hex().to_string());
        index.save(|path, bytes| std::fs::write(path, bytes));

        let reloaded = FileIndex::new(dir.path().join("index.json"));
        assert_eq!(reloaded.hash(&file).unwrap(), first);
        assert!(!reloaded.memo().changed, "the memo answered");

        // Same size, new content: the times move, so the memo is not trusted.
        std::fs::write(&file, "v 1 0 0\n").unwrap();
        let changed = reloaded.hash(&file).unwrap();
        assert_eq!(changed, blake3::hash(b"v 1 0 0\n").to_hex().to_string());
    }

    #[test]
    fn a_corrupt_index_is_ignored() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("index.json"), "{not json").unwrap();
        let file = dir.path().join("a.json");
        std::fs::write(&file, "[]").unwrap();
        let index = FileIndex::new(dir.path().join("index.json"));
        assert_eq!(
            index.hash(&file).unwrap(),
            blake3::hash(b"[]").to_hex().to_string()
        );
    }
}

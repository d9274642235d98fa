//! Listing the files of an input folder (a mesh folder, an AffordPose download) safely:
//! symbolic links are followed but a link back into the walk is reported, not followed
//! again, and only regular files are listed, so a FIFO or a link to `/dev/zero` named
//! `x.obj` can neither block the read nor be hashed forever.

use std::path::{Path, PathBuf};

/// Deeper than any dataset layout; bounds the walk of a folder such as `/proc`.
const MAX_DEPTH: usize = 32;

/// What [`regular_files`] found.
#[derive(Debug, Default)]
pub struct Listing {
    /// Regular files whose name `wanted` accepted, sorted by path.
    pub files: Vec<PathBuf>,
    /// Entries that `wanted` accepted but that cannot be read as files, each with why:
    /// a folder, a device, a FIFO, a broken link or a link loop.
    pub skipped: Vec<String>,
}

/// Every regular file under `root` (at most 32 folders deep) whose path `wanted` accepts.
pub fn regular_files(root: &Path, wanted: impl Fn(&Path) -> bool) -> Listing {
    let mut listing = Listing::default();
    let walk = walkdir::WalkDir::new(root)
        .follow_links(true)
        .max_depth(MAX_DEPTH)
        .sort_by_file_name();
    for entry in walk {
        match entry {
            Ok(e) if e.file_type().is_dir() => {
                if e.depth() > 0 && wanted(e.path()) {
                    listing
                        .skipped
                        .push(format!("{}: a folder, not a file", e.path().display()));
                }
            }
            Ok(e) if wanted(e.path()) => {
                if e.file_type().is_file() {
                    listing.files.push(e.into_path());
                } else {
                    listing.skipped.push(format!(
                        "{}: not a regular file (a device, FIFO or socket)",
                        e.path().display()
                    ));
                }
            }
            Ok(_) => {}
            Err(e) => {
                let path = e.path().map_or(String::new(), |p| p.display().to_string());
                let why = if e.loop_ancestor().is_some() {
                    "a link back to a folder that contains it (not followed)".to_string()
                } else {
                    e.io_error()
                        .map_or_else(|| e.to_string(), |io| io.to_string())
                };
                // A link loop or an unreadable entry is only worth reporting where it could
                // have been an input.
                if e.path().is_none_or(&wanted) || e.loop_ancestor().is_some() {
                    listing.skipped.push(format!("{path}: {why}"));
                }
            }
        }
    }
    listing.files.sort();
    listing
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;
    use std::os::unix::fs::symlink;

    fn obj(p: &Path) -> bool {
        p.extension().is_some_and(|e| e == "obj")
    }

    #[test]
    fn link_loops_fifos_and_devices_are_skipped_not_followed() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        std::fs::create_dir(root.join("cat")).unwrap();
        std::fs::write(root.join("cat/cube.obj"), "v 0 0 0\n").unwrap();
        symlink(".", root.join("a")).unwrap();
        symlink(".", root.join("b")).unwrap();
        symlink("..", root.join("cat/up")).unwrap();
        symlink("/dev/zero", root.join("cat/zero.obj")).unwrap();
        symlink("missing.obj", root.join("cat/dangling.obj")).unwrap();
        std::fs::create_dir(root.join("cat/folder.obj")).unwrap();
        let fifo = root.join("cat/pipe.obj");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        let listing = regular_files(root, obj);
        assert_eq!(listing.files, vec![root.join("cat/cube.obj")]);
        let skipped = listing.skipped.join("\n");
        for name in ["zero.obj", "dangling.obj", "folder.obj"] {
            assert!(skipped.contains(name), "{name} not reported in:\n{skipped}");
        }
        if made.is_ok_and(|s| s.success()) {
            assert!(skipped.contains("pipe.obj"), "{skipped}");
        }
        assert!(skipped.contains("a link back"), "{skipped}");
    }
}

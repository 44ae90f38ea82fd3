//! Checkpoint folders that a crash cannot leave half-written.
//!
//! A run keeps its resumable state in `<out>/checkpoint/`. A new one is written whole into
//! `checkpoint.new/`, the current one is moved to `checkpoint.old/`, the new one takes its place,
//! and only then is the old one removed. At every moment one of `checkpoint/` or
//! `checkpoint.old/` is complete, and [`find`] returns it.
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

const CURRENT: &str = "checkpoint";
const NEW: &str = "checkpoint.new";
const OLD: &str = "checkpoint.old";

/// The complete checkpoint folder of the run in `out`: `checkpoint/`, or `checkpoint.old/` when
/// a write was cut short between its two renames. Complete means it holds `marker`, the file a
/// checkpoint writes last.
pub fn find(out: &Path, marker: &str) -> Option<PathBuf> {
    [CURRENT, OLD]
        .iter()
        .map(|d| out.join(d))
        .find(|d| d.join(marker).is_file())
}

fn remove(dir: &Path) -> Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    Ok(())
}

/// Write a new checkpoint of the run in `out`: `fill` writes the files into the folder it is
/// given (it must write the marker file last); the folder then replaces `checkpoint/`.
pub fn write(out: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let (new, cur, old) = (out.join(NEW), out.join(CURRENT), out.join(OLD));
    remove(&new)?;
    std::fs::create_dir_all(&new).with_context(|| format!("creating {}", new.display()))?;
    fill(&new)?;
    if cur.exists() {
        // only now is checkpoint.old no longer needed: checkpoint/ is whole and takes its place
        remove(&old)?;
        std::fs::rename(&cur, &old).with_context(|| format!("moving {} aside", cur.display()))?;
    }
    std::fs::rename(&new, &cur).with_context(|| format!("installing {}", cur.display()))?;
    remove(&old)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_checkpoint_replaces_the_old_and_a_cut_write_falls_back() {
        let dir = std::env::temp_dir().join(format!("usview-ckpt-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(find(&dir, "state"), None);
        let put = |v: &'static str| move |d: &Path| -> Result<()> { Ok(std::fs::write(d.join("state"), v)?) };
        write(&dir, put("1")).unwrap();
        write(&dir, put("2")).unwrap();
        let found = find(&dir, "state").unwrap();
        assert_eq!(found, dir.join("checkpoint"));
        assert_eq!(std::fs::read_to_string(found.join("state")).unwrap(), "2");
        assert!(!dir.join("checkpoint.old").exists() && !dir.join("checkpoint.new").exists());
        // a write cut between its renames: only checkpoint.old is whole
        std::fs::rename(dir.join("checkpoint"), dir.join("checkpoint.old")).unwrap();
        assert_eq!(find(&dir, "state"), Some(dir.join("checkpoint.old")));
        // a failing fill leaves what was there
        assert!(write(&dir, |_| anyhow::bail!("disk full")).is_err());
        assert_eq!(find(&dir, "state"), Some(dir.join("checkpoint.old")));
        write(&dir, put("3")).unwrap();
        assert_eq!(std::fs::read_to_string(dir.join("checkpoint/state")).unwrap(), "3");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

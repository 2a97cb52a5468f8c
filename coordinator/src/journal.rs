//! The coordinator's journal, `episodes.jsonl` in its `--out` directory: one JSON record per
//! finished episode ([`Finished`]), appended as reports arrive and read back on start, so a
//! restarted coordinator resumes its campaign instead of re-running what is done.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::campaign::Finished;

/// File name of the journal inside the output directory.
pub const FILE: &str = "episodes.jsonl";

/// An open journal, appending.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: std::fs::File,
}

impl Journal {
    /// Opens (creating) `dir/episodes.jsonl`; returns it with the records already there, in
    /// order. A line that does not parse is skipped with a warning.
    pub fn open(dir: &Path) -> std::io::Result<(Self, Vec<Finished>)> {
        std::fs::create_dir_all(dir)?;
        let path = dir.join(FILE);
        let mut records = Vec::new();
        if let Ok(text) = std::fs::read_to_string(&path) {
            for (n, line) in text.lines().enumerate() {
                match serde_json::from_str::<Finished>(line) {
                    Ok(f) => records.push(f),
                    Err(err) => {
                        tracing::warn!(line = n + 1, %err, "{FILE}: skipping a bad line")
                    }
                }
            }
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)?;
        Ok((Self { path, file }, records))
    }

    /// Where it is.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one record.
    pub fn append(&mut self, f: &Finished) -> std::io::Result<()> {
        let line = serde_json::to_string(f).map_err(std::io::Error::other)?;
        writeln!(self.file, "{line}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::campaign::Phase;

    fn finished(i: u64) -> Finished {
        Finished {
            episode_id: format!("e{i}"),
            phase: Phase::Train,
            fleets: vec!["A".into()],
            versions: vec![i],
            actor: "x".into(),
            t_s: 0.5,
            record: skysep_sim::metrics::EpisodeRecord {
                episode: i,
                ..Default::default()
            },
        }
    }

    #[test]
    fn records_read_back_in_order_after_reopening() {
        let dir = std::env::temp_dir().join(format!("skysep-journal-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let (mut j, old) = Journal::open(&dir).unwrap();
        assert!(old.is_empty());
        for i in 0..3 {
            j.append(&finished(i)).unwrap();
        }
        drop(j);
        let (_, back) = Journal::open(&dir).unwrap();
        assert_eq!(back, (0..3).map(finished).collect::<Vec<_>>());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

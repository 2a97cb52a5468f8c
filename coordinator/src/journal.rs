//! The coordinator's journal, `episodes.jsonl` in its `--out` directory: one record per
//! finished episode ([`Finished`]), appended as reports arrive and read back on start, so a
//! restarted coordinator resumes its campaign instead of re-running what is done.
//!
//! Crash consistency (docs/service.md#the-journal):
//! - a record is one line, written with one `write` and made durable with `fdatasync` before
//!   the episode counts as journaled (per record: ~0.2 ms here, far under an episode);
//! - each line is a JSON object whose first field, `crc32`, is the CRC-32 of the rest of the
//!   line's object text, so a torn or merged line is detected, not misread;
//! - a record is journaled only if it reads back equal to itself (no NaN written as `null`,
//!   no float that does not round-trip);
//! - on open, the first line that is incomplete, fails its checksum or does not parse ends the
//!   good records: the file is cut back to the last good record, and what was cut is reported
//!   ([`Recovery`]). Cut episodes are simply run again.
//!
//! Lines of older coordinators (no `crc32` field) are read as they are.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::campaign::Finished;

/// File name of the journal inside the output directory.
pub const FILE: &str = "episodes.jsonl";

/// The start of every checksummed line: `{"crc32":"` + 8 hex digits + `",`.
const PREFIX: &str = "{\"crc32\":\"";
const PREFIX_LEN: usize = PREFIX.len() + 8 + 2;

/// Why the journal could not be opened or written.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// Reading, writing, syncing or truncating the file failed.
    #[error("journal {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// The record would not read back equal to itself (a non-finite or non-round-tripping
    /// value); it is not written.
    #[error("journal: record of episode {0} would not read back exactly; not written")]
    NotExact(String),
}

/// What opening found.
#[derive(Debug, Default, PartialEq)]
pub struct Recovery {
    /// The good records, in order.
    pub records: Vec<Finished>,
    /// Bytes cut from the end (a torn or corrupt tail), 0 when the file was clean.
    pub cut_bytes: u64,
    /// Lines (complete or not) in the cut tail.
    pub cut_lines: usize,
    /// Why the first cut line was refused.
    pub reason: Option<String>,
}

/// An open journal, appending.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: std::fs::File,
}

/// The line (with its newline) that journals `f`.
pub fn encode(f: &Finished) -> Result<String, JournalError> {
    let body =
        serde_json::to_string(f).map_err(|_| JournalError::NotExact(f.episode_id.clone()))?;
    match serde_json::from_str::<Finished>(&body) {
        Ok(back) if back == *f => {}
        _ => return Err(JournalError::NotExact(f.episode_id.clone())),
    }
    let crc = crc32fast::hash(body.as_bytes());
    // `body` is a JSON object with fields: `{"episode_id":...}`.
    Ok(format!("{PREFIX}{crc:08x}\",{}\n", &body[1..]))
}

/// The record of one line (without its newline), or why it is refused.
pub fn decode(line: &str) -> Result<Finished, String> {
    if let Some(rest) = line.strip_prefix(PREFIX) {
        let (hex, body) = (rest.get(..8), line.get(PREFIX_LEN..));
        let (Some(hex), Some(body)) = (hex, body) else {
            return Err("line too short for its checksum".into());
        };
        if rest.get(8..10) != Some("\",") {
            return Err("malformed checksum field".into());
        }
        let want = u32::from_str_radix(hex, 16).map_err(|_| "checksum is not hex".to_string())?;
        let body = format!("{{{body}");
        let got = crc32fast::hash(body.as_bytes());
        if got != want {
            return Err(format!("checksum {got:08x} does not match {want:08x}"));
        }
        serde_json::from_str(&body).map_err(|e| e.to_string())
    } else {
        // An older coordinator's line: no checksum to verify.
        serde_json::from_str(line).map_err(|e| e.to_string())
    }
}

impl Journal {
    /// Opens (creating) `dir/episodes.jsonl`, cutting a torn or corrupt tail; returns it with
    /// what it found.
    pub fn open(dir: &Path) -> Result<(Self, Recovery), JournalError> {
        let path = dir.join(FILE);
        let io = |source| JournalError::Io {
            path: path.display().to_string(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(io)?;
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(io(e)),
        };
        let mut rec = Recovery::default();
        let mut good = 0usize;
        let mut at = 0usize;
        while at < bytes.len() {
            let Some(n) = bytes[at..].iter().position(|&b| b == b'\n') else {
                rec.reason = Some("last line has no newline (torn write)".into());
                break;
            };
            let line = std::str::from_utf8(&bytes[at..at + n]).map_err(|e| e.to_string());
            match line.and_then(decode) {
                Ok(f) => rec.records.push(f),
                Err(e) => {
                    rec.reason = Some(format!("line {}: {e}", rec.records.len() + 1));
                    break;
                }
            }
            at += n + 1;
            good = at;
        }
        if good < bytes.len() {
            rec.cut_bytes = (bytes.len() - good) as u64;
            rec.cut_lines = bytes[good..]
                .split(|&b| b == b'\n')
                .filter(|l| !l.is_empty())
                .count();
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io)?;
        if rec.cut_bytes > 0 {
            file.set_len(good as u64).map_err(io)?;
            file.sync_all().map_err(io)?;
        }
        Ok((Self { path, file }, rec))
    }

    /// Where it is.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one record durably: one write, then `fdatasync`. An error means the record
    /// may not be on disk; the caller must treat the journal as failed.
    pub fn append(&mut self, f: &Finished) -> Result<(), JournalError> {
        let line = encode(f)?;
        let io = |source| JournalError::Io {
            path: self.path.display().to_string(),
            source,
        };
        self.file.write_all(line.as_bytes()).map_err(io)?;
        self.file.sync_data().map_err(io)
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
            // Floats that a lossy writer or parser would change.
            t_s: 0.1 + 0.2 + i as f64,
            record: skysep_sim::metrics::EpisodeRecord {
                episode: i,
                seed: u64::MAX - i,
                ..Default::default()
            },
            // Every other record carries fairness weights, which must read back bit for bit.
            progress_scales: if i.is_multiple_of(2) {
                Vec::new()
            } else {
                vec![1.0 / 3.0, 2.5]
            },
        }
    }

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("skysep-journal-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn write(d: &Path, n: u64) {
        let (mut j, _) = Journal::open(d).unwrap();
        for i in 0..n {
            j.append(&finished(i)).unwrap();
        }
    }

    #[test]
    fn records_read_back_exactly_after_reopening() {
        let d = dir("exact");
        write(&d, 3);
        let (_, r) = Journal::open(&d).unwrap();
        assert_eq!(r.records, (0..3).map(finished).collect::<Vec<_>>());
        assert_eq!((r.cut_bytes, r.cut_lines, r.reason), (0, 0, None));
    }

    #[test]
    fn a_torn_last_line_is_cut_and_appending_continues_after_the_good_records() {
        let d = dir("torn");
        write(&d, 3);
        let line = encode(&finished(3)).unwrap();
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(d.join(FILE))
            .unwrap();
        f.write_all(&line.as_bytes()[..line.len() / 2]).unwrap();
        drop(f);
        let (mut j, r) = Journal::open(&d).unwrap();
        assert_eq!(r.records.len(), 3);
        assert_eq!((r.cut_bytes as usize, r.cut_lines), (line.len() / 2, 1));
        assert!(r.reason.unwrap().contains("torn"));
        j.append(&finished(3)).unwrap();
        drop(j);
        let (_, r) = Journal::open(&d).unwrap();
        assert_eq!(r.records, (0..4).map(finished).collect::<Vec<_>>());
    }

    #[test]
    fn a_corrupt_or_merged_line_ends_the_good_records() {
        let d = dir("corrupt");
        write(&d, 4);
        let text = std::fs::read_to_string(d.join(FILE)).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        // Line 2 loses its newline and merges with line 3, as a lost write would leave it.
        let merged = format!("{}\n{}{}\n{}\n", lines[0], lines[1], lines[2], lines[3]);
        std::fs::write(d.join(FILE), &merged).unwrap();
        let (_, r) = Journal::open(&d).unwrap();
        assert_eq!(r.records, vec![finished(0)]);
        assert_eq!(r.cut_lines, 2);
        // A flipped digit inside a record fails its checksum.
        let d = dir("flip");
        write(&d, 2);
        let t = std::fs::read_to_string(d.join(FILE)).unwrap();
        std::fs::write(d.join(FILE), t.replacen("\"e1\"", "\"e7\"", 1)).unwrap();
        let (_, r) = Journal::open(&d).unwrap();
        assert_eq!(r.records, vec![finished(0)]);
        assert!(r.reason.unwrap().contains("checksum"));
    }

    #[test]
    fn a_record_that_would_not_read_back_exactly_is_not_written() {
        let d = dir("nan");
        let (mut j, _) = Journal::open(&d).unwrap();
        let mut f = finished(0);
        f.t_s = f64::NAN; // serde_json would write null
        assert!(matches!(j.append(&f), Err(JournalError::NotExact(_))));
        assert_eq!(std::fs::read(d.join(FILE)).unwrap().len(), 0);
    }

    #[test]
    fn a_full_disk_is_an_error_not_a_silent_loss() {
        let (mut j, _) = Journal::open(&dir("full")).unwrap();
        // /dev/full refuses every write with ENOSPC, as a full volume does.
        j.file = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/full")
            .unwrap();
        match j.append(&finished(0)) {
            Err(JournalError::Io { source, .. }) => {
                assert_eq!(source.raw_os_error(), Some(28), "{source}") // ENOSPC
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn an_older_coordinators_lines_without_checksums_still_read() {
        let d = dir("legacy");
        std::fs::create_dir_all(&d).unwrap();
        let old = serde_json::to_string(&finished(5)).unwrap();
        std::fs::write(d.join(FILE), format!("{old}\n")).unwrap();
        let (_, r) = Journal::open(&d).unwrap();
        assert_eq!(r.records, vec![finished(5)]);
    }
}

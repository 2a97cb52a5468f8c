//! TensorBoard event files: scalars written as TensorFlow `Event` records in TFRecord framing,
//! so that `tensorboard --logdir` shows a run live (docs/observability.md#tensorboard).
//!
//! A record is `u64 length (LE) · u32 masked CRC-32C of the length · data · u32 masked CRC-32C
//! of the data`, the mask being `((crc >> 15) | (crc << 17)) + 0xa282ead8`; the first record
//! of a file says `brain.Event:2`. TensorBoard reads every `events.out.tfevents.*` file of a
//! directory as one run, so a fleet's learner and the coordinator each write their own file
//! into the fleet's directory and their scalars show together.
//!
//! No crate on crates.io writes this format with the prost we already use and without
//! pulling in image and protobuf-v2 stacks, so the framing (30 lines) is here and the
//! messages are generated from `node/tensorboard/event.proto`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

use prost::Message;
use skysep_sim::metrics::FleetEpisode;

/// The generated `skysep.tensorboard` messages (TensorFlow's field numbers).
#[allow(missing_docs, clippy::all, clippy::unwrap_used)]
pub mod event {
    include!(concat!(env!("OUT_DIR"), "/skysep.tensorboard.rs"));
}

use event::{Event, Summary, event::What, summary, summary::Value};

/// Why an event file could not be read back.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file ends inside a record.
    #[error("event file truncated at byte {0}")]
    Truncated(usize),
    /// A length or data CRC does not match.
    #[error("event record at byte {0}: CRC mismatch")]
    Crc(usize),
    /// The data is not an `Event`.
    #[error("event record at byte {0}: {1}")]
    Decode(usize, prost::DecodeError),
}

fn masked_crc(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    (crc.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// One TFRecord: framing around `data`.
pub fn frame(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

/// Every event of an event file's bytes, checking both CRCs of each record.
pub fn read_events(bytes: &[u8]) -> Result<Vec<Event>, ReadError> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        let head = bytes.get(at..at + 12).ok_or(ReadError::Truncated(at))?;
        let (len_bytes, len_crc) = head.split_at(8);
        if masked_crc(len_bytes).to_le_bytes() != len_crc {
            return Err(ReadError::Crc(at));
        }
        let mut len = [0u8; 8];
        len.copy_from_slice(len_bytes);
        let len = usize::try_from(u64::from_le_bytes(len)).map_err(|_| ReadError::Truncated(at))?;
        let end = (at + 12).checked_add(len).ok_or(ReadError::Truncated(at))?;
        let data = bytes.get(at + 12..end).ok_or(ReadError::Truncated(at))?;
        let crc = bytes.get(end..end + 4).ok_or(ReadError::Truncated(at))?;
        if masked_crc(data).to_le_bytes() != crc {
            return Err(ReadError::Crc(at));
        }
        out.push(Event::decode(data).map_err(|e| ReadError::Decode(at, e))?);
        at = end + 4;
    }
    Ok(out)
}

fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// An open event file.
#[derive(Debug)]
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// A new event file in `dir` (created if missing), named
    /// `events.out.tfevents.<unix seconds>.<host>.<pid>.<n>.<label>` so that several writers
    /// of one directory never collide.
    pub fn create(dir: &Path, label: &str) -> std::io::Result<Self> {
        static N: AtomicU64 = AtomicU64::new(0);
        std::fs::create_dir_all(dir)?;
        let host = std::fs::read_to_string("/etc/hostname")
            .ok()
            .map(|h| h.trim().to_string())
            .filter(|h| {
                !h.is_empty()
                    && h.chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '.')
            })
            .unwrap_or_else(|| "localhost".into());
        let label: String = label
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let path = dir.join(format!(
            "events.out.tfevents.{}.{host}.{}.{}.{label}",
            now_s() as u64,
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let mut w = Self {
            out: BufWriter::new(File::create(&path)?),
            path,
        };
        w.write(&Event {
            wall_time: now_s(),
            step: 0,
            what: Some(What::FileVersion("brain.Event:2".into())),
        })?;
        w.out.flush()?;
        Ok(w)
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, e: &Event) -> std::io::Result<()> {
        self.out.write_all(&frame(&e.encode_to_vec()))
    }

    /// Scalars at `step`, in one event; non-finite values are left out (TensorBoard cannot
    /// draw them). Flushed, so that TensorBoard sees them while the run goes on.
    pub fn scalars(&mut self, step: u64, values: &[(&str, f64)]) -> std::io::Result<()> {
        let value: Vec<Value> = values
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(tag, v)| Value {
                tag: (*tag).to_string(),
                value: Some(summary::value::Value::SimpleValue(*v as f32)),
            })
            .collect();
        if value.is_empty() {
            return Ok(());
        }
        self.write(&Event {
            wall_time: now_s(),
            step: i64::try_from(step).unwrap_or(i64::MAX),
            what: Some(What::Summary(Summary { value })),
        })?;
        self.out.flush()
    }
}

/// A fleet's share of one episode as scalars, each tag under `prefix` (`episode` for
/// training, `eval` for held-out episodes).
pub fn episode_scalars(prefix: &str, f: &FleetEpisode, version: u64) -> Vec<(String, f64)> {
    let mut v = vec![
        (
            format!("{prefix}/return_per_aircraft"),
            f.reward_sum / f64::from(f.aircraft.max(1)),
        ),
        (format!("{prefix}/arrivals"), f64::from(f.successes)),
        (format!("{prefix}/nmac_losses"), f64::from(f.nmac_losses)),
        (format!("{prefix}/truncated"), f64::from(f.truncated)),
        (format!("{prefix}/policy_version"), version as f64),
    ];
    if f.successes > 0 {
        v.push((
            format!("{prefix}/mission_time_min"),
            f.mission_time_sum_s / f64::from(f.successes) / 60.0,
        ));
    }
    v
}

/// [`EventWriter::scalars`] for owned tags.
pub fn write_owned(
    w: &mut EventWriter,
    step: u64,
    values: &[(String, f64)],
) -> std::io::Result<()> {
    let borrowed: Vec<(&str, f64)> = values.iter().map(|(t, v)| (t.as_str(), *v)).collect();
    w.scalars(step, &borrowed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_crc_is_castagnolis_masked_as_tensorflow_does() {
        // CRC-32C of "123456789" is 0xE3069283 (RFC 3720's check value); masked as
        // TensorFlow's `crc32c::Mask`: ((crc >> 15) | (crc << 17)) + 0xa282ead8.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(masked_crc(b"123456789"), 0xc78a_b0e5);
    }

    #[test]
    fn scalars_read_back_with_their_steps_and_the_file_version_first() {
        let dir = std::env::temp_dir().join(format!("skysep-tb-{}", std::process::id()));
        let mut w = EventWriter::create(&dir, "test").expect("create");
        w.scalars(3, &[("a/x", 1.5), ("a/y", f64::NAN)])
            .expect("write");
        w.scalars(4, &[("a/x", 0.0)]).expect("write");
        let events = read_events(&std::fs::read(w.path()).expect("read")).expect("parse");
        assert_eq!(events.len(), 3);
        assert_eq!(
            events[0].what,
            Some(What::FileVersion("brain.Event:2".into()))
        );
        let Some(What::Summary(s)) = &events[1].what else {
            panic!("a summary")
        };
        assert_eq!(events[1].step, 3);
        assert_eq!(s.value.len(), 1, "the NaN is left out");
        assert_eq!(s.value[0].tag, "a/x");
        assert_eq!(
            s.value[0].value,
            Some(summary::value::Value::SimpleValue(1.5))
        );
        assert_eq!(events[2].step, 4);
        let Some(What::Summary(s)) = &events[2].what else {
            panic!("a summary")
        };
        // A zero is a value, not an absent field (TensorBoard would drop it).
        assert_eq!(
            s.value[0].value,
            Some(summary::value::Value::SimpleValue(0.0))
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_flipped_byte_or_a_cut_file_is_an_error_not_an_event() {
        let data = frame(&Event::default().encode_to_vec());
        let mut bad = data.clone();
        let last = bad.len() - 5;
        bad[last] ^= 1;
        assert!(read_events(&bad).is_err());
        assert!(matches!(
            read_events(&data[..data.len() - 1]),
            Err(ReadError::Truncated(0))
        ));
    }
}

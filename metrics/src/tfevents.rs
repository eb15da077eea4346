//! TensorBoard event files, so `tensorboard --logdir runs/` shows the same scalars as the csv.
//!
//! The format (TensorFlow's `record_writer` and `event.proto`): each record is
//! `u64 length (LE) | u32 masked_crc32c(length bytes) | data | u32 masked_crc32c(data)`, where
//! data is a serialized `Event`. The first event carries `file_version = "brain.Event:2"`.
//! Only the fields we write are declared here.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::time::{SystemTime, UNIX_EPOCH};

use crate::{MetricsError, io_err};

#[derive(Clone, PartialEq, prost::Message)]
pub struct Event {
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    #[prost(int64, tag = "2")]
    pub step: i64,
    #[prost(string, optional, tag = "3")]
    pub file_version: Option<String>,
    #[prost(message, optional, tag = "5")]
    pub summary: Option<Summary>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Summary {
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<SummaryValue>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct SummaryValue {
    #[prost(string, tag = "1")]
    pub tag: String,
    #[prost(float, optional, tag = "2")]
    pub simple_value: Option<f32>,
}

/// CRC32C masked as TensorFlow does, so that a CRC of data containing CRCs stays well mixed.
pub fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c::crc32c(data);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

pub struct EventWriter {
    out: BufWriter<File>,
    path: std::path::PathBuf,
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

impl EventWriter {
    /// Starts a new event file in `dir`, named as TensorBoard expects.
    pub fn create(dir: &Path) -> Result<Self, MetricsError> {
        let host = std::fs::read_to_string("/etc/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "localhost".into());
        let base = format!(
            "events.out.tfevents.{}.{host}.{}",
            now() as u64,
            std::process::id()
        );
        // a run resumed within the same second by the same process must not truncate the
        // file it wrote before: never open an existing one
        let mut n = 0u32;
        let (path, file) = loop {
            let path = dir.join(if n == 0 {
                base.clone()
            } else {
                format!("{base}.{n}")
            });
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(f) => break (path, f),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 1000 => n += 1,
                Err(e) => return Err(io_err(&path)(e)),
            }
        };
        let mut w = EventWriter {
            out: BufWriter::new(file),
            path,
        };
        w.write_event(&Event {
            wall_time: now(),
            step: 0,
            file_version: Some("brain.Event:2".into()),
            summary: None,
        })?;
        Ok(w)
    }

    fn write_event(&mut self, e: &Event) -> Result<(), MetricsError> {
        let rec = encode_record(e);
        self.out.write_all(&rec).map_err(io_err(&self.path))?;
        self.out.flush().map_err(io_err(&self.path))
    }

    /// One event holding every finite scalar of the row.
    pub fn scalars(&mut self, step: i64, metrics: &[(&str, f64)]) -> Result<(), MetricsError> {
        let value = metrics
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(k, v)| SummaryValue {
                tag: k.to_string(),
                simple_value: Some(*v as f32),
            })
            .collect();
        self.write_event(&Event {
            wall_time: now(),
            step,
            file_version: None,
            summary: Some(Summary { value }),
        })
    }
}

/// Reads every event of a file back, checking both CRCs of each record.
pub fn read_events(path: &Path) -> Result<Vec<Event>, String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    let (events, bad) = decode_records(&bytes);
    match bad {
        Some(e) => Err(e),
        None => Ok(events),
    }
}

/// The events of `bytes` up to the first record that does not check out, and what was wrong
/// with it. Sizes come from the file, so every offset is checked arithmetic.
fn decode_records(bytes: &[u8]) -> (Vec<Event>, Option<String>) {
    let mut out = Vec::new();
    let mut i = 0usize;
    while i < bytes.len() {
        let Some(head) = bytes.get(i..i.saturating_add(12)).filter(|h| h.len() == 12) else {
            return (out, Some(format!("truncated record header at byte {i}")));
        };
        let len_bytes = &head[..8];
        let crc = u32::from_le_bytes(head[8..12].try_into().expect("4 bytes"));
        if crc != masked_crc(len_bytes) {
            return (out, Some(format!("bad length crc at byte {i}")));
        }
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes"));
        let start = i + 12;
        let end = usize::try_from(len)
            .ok()
            .and_then(|l| start.checked_add(l))
            .filter(|&e| e.checked_add(4).is_some_and(|e4| e4 <= bytes.len()));
        let Some(end) = end else {
            return (out, Some(format!("truncated record at byte {i}")));
        };
        let data = &bytes[start..end];
        let crc = u32::from_le_bytes(bytes[end..end + 4].try_into().expect("4 bytes"));
        if crc != masked_crc(data) {
            return (out, Some(format!("bad data crc at byte {start}")));
        }
        match prost::Message::decode(data) {
            Ok(e) => out.push(e),
            Err(e) => return (out, Some(e.to_string())),
        }
        i = end + 4;
    }
    (out, None)
}

fn encode_record(e: &Event) -> Vec<u8> {
    let data = prost::Message::encode_to_vec(e);
    let len = (data.len() as u64).to_le_bytes();
    let mut rec = Vec::with_capacity(data.len() + 16);
    rec.extend_from_slice(&len);
    rec.extend_from_slice(&masked_crc(&len).to_le_bytes());
    rec.extend_from_slice(&data);
    rec.extend_from_slice(&masked_crc(&data).to_le_bytes());
    rec
}

/// Drops, from every event file in `dir`, the scalars of steps after `iteration` and any
/// record a killed writer left half-written, so that a resumed run, which logs those steps
/// again in a new file, leaves each step in the directory once. Files are rewritten
/// atomically; one that reads cleanly and holds nothing to drop is left alone.
pub fn drop_events_after(dir: &Path, iteration: u64) -> Result<(), MetricsError> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Ok(());
    };
    for e in rd.filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().into_owned();
        if !name.starts_with("events.out.tfevents.") {
            continue;
        }
        let path = e.path();
        let bytes = std::fs::read(&path).map_err(io_err(&path))?;
        let (events, bad) = decode_records(&bytes);
        let keep = |ev: &Event| ev.summary.is_none() || ev.step as i128 <= iteration as i128;
        let dropped = events.iter().filter(|ev| !keep(ev)).count();
        if bad.is_none() && dropped == 0 {
            continue;
        }
        let kept: Vec<u8> = events
            .iter()
            .filter(|ev| keep(ev))
            .flat_map(encode_record)
            .collect();
        tracing::warn!(file = %path.display(), dropped, damaged = ?bad, iteration, "event records after the checkpoint dropped");
        crate::write_atomic(&path, &kept)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_crc_matches_tensorflows_known_value() {
        // crc32c("123456789") = 0xe3069283, the standard check value; masked as TensorFlow does
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(
            masked_crc(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8)
        );
    }

    #[test]
    fn event_file_reads_back_with_valid_crcs() {
        let d = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(d.path()).unwrap();
        w.scalars(3, &[("charts/episode_return", 12.5), ("x", f64::NAN)])
            .unwrap();
        let path = w.path.clone();
        drop(w);
        let events = read_events(&path).unwrap();
        assert_eq!(events.len(), 2);
        assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
        let s = events[1].summary.as_ref().unwrap();
        assert_eq!(events[1].step, 3);
        assert_eq!(s.value.len(), 1);
        assert_eq!(s.value[0].tag, "charts/episode_return");
        assert_eq!(s.value[0].simple_value, Some(12.5));
    }
}

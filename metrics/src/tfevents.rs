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
        let path = dir.join(format!(
            "events.out.tfevents.{}.{host}.{}",
            now() as u64,
            std::process::id()
        ));
        let file = File::create(&path).map_err(io_err(&path))?;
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
        let data = prost::Message::encode_to_vec(e);
        let len = (data.len() as u64).to_le_bytes();
        let mut rec = Vec::with_capacity(data.len() + 16);
        rec.extend_from_slice(&len);
        rec.extend_from_slice(&masked_crc(&len).to_le_bytes());
        rec.extend_from_slice(&data);
        rec.extend_from_slice(&masked_crc(&data).to_le_bytes());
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
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let need = |i: usize, n: usize| {
            if i + n > bytes.len() {
                Err("truncated record".to_string())
            } else {
                Ok(())
            }
        };
        need(i, 12)?;
        let len_bytes = &bytes[i..i + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().expect("8 bytes")) as usize;
        let crc = u32::from_le_bytes(bytes[i + 8..i + 12].try_into().expect("4 bytes"));
        if crc != masked_crc(len_bytes) {
            return Err(format!("bad length crc at byte {i}"));
        }
        i += 12;
        need(i, len + 4)?;
        let data = &bytes[i..i + len];
        let crc = u32::from_le_bytes(bytes[i + len..i + len + 4].try_into().expect("4 bytes"));
        if crc != masked_crc(data) {
            return Err(format!("bad data crc at byte {i}"));
        }
        out.push(prost::Message::decode(data).map_err(|e| e.to_string())?);
        i += len + 4;
    }
    Ok(out)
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
        let d = std::env::temp_dir().join(format!("mscv-tfevents-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let mut w = EventWriter::create(&d).unwrap();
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
        std::fs::remove_dir_all(&d).unwrap();
    }
}

//! Per-iteration training metrics, written three ways: a CSV file (one row per iteration, the
//! columns set by the first row, widened when a later row brings a new metric), TensorBoard event files (scalars under namespaced tags such as
//! `charts/episode_return`), and a PNG learning curve.
//!
//! # Layout
//! - [`MetricsLog`]: the writer a trainer holds; `log(step, &[(name, value)])`.
//! - [`tfevents`]: the TensorBoard event-file format (length-prefixed records, masked CRC32C).
//! - [`plot`]: learning-curve PNGs from one or more series, with a band for the seeds' spread.

pub mod plot;
pub mod tfevents;

use std::fs::File;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    #[error("io error on {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("csv error: {0}")]
    Csv(#[from] csv::Error),
    #[error("plot error: {0}")]
    Plot(String),
}

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> MetricsError + '_ {
    move |source| MetricsError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `metrics.csv` and a TensorBoard event file into one run directory.
pub struct MetricsLog {
    dir: PathBuf,
    csv: csv::Writer<File>,
    columns: Option<Vec<String>>,
    events: tfevents::EventWriter,
}

impl MetricsLog {
    /// Creates `dir` and starts `dir/metrics.csv` (truncating it unless `append`) and a new
    /// event file. With `append` (a resumed run) the csv continues after its existing rows.
    pub fn create(dir: &Path, append: bool) -> Result<Self, MetricsError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let path = dir.join("metrics.csv");
        let mut columns = None;
        if append && path.exists() {
            let mut r = csv::Reader::from_path(&path)?;
            columns = Some(r.headers()?.iter().map(str::to_string).collect());
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .write(true)
            .append(append)
            .truncate(!append)
            .open(&path)
            .map_err(io_err(&path))?;
        let csv = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(file);
        let events = tfevents::EventWriter::create(dir)?;
        Ok(MetricsLog {
            dir: dir.to_path_buf(),
            csv,
            columns,
            events,
        })
    }

    /// Continues the run in `dir` from its checkpoint at `iteration`: rows of later steps (a
    /// crashed run wrote them after its last checkpoint, and the resumed run logs those steps
    /// again) are dropped first, so that every step appears once.
    pub fn resume(dir: &Path, iteration: u64) -> Result<Self, MetricsError> {
        drop_rows_after(&dir.join("metrics.csv"), iteration)?;
        tfevents::drop_events_after(dir, iteration)?;
        Self::create(dir, true)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Logs one row. Names are namespaced (`charts/episode_return`, `losses/model`); the csv
    /// column is the name as given. NaN is written as an empty csv cell and skipped in the
    /// event file.
    pub fn log(&mut self, step: u64, metrics: &[(&str, f64)]) -> Result<(), MetricsError> {
        match &self.columns {
            None => {
                let mut header = vec!["step".to_string()];
                header.extend(metrics.iter().map(|(k, _)| k.to_string()));
                self.csv.write_record(&header)?;
                self.columns = Some(header);
            }
            Some(cols) => {
                let new: Vec<String> = metrics
                    .iter()
                    .filter(|(k, _)| !cols.iter().any(|c| c == k))
                    .map(|(k, _)| k.to_string())
                    .collect();
                if !new.is_empty() {
                    // a metric that first shows up later (a resumed run of a newer build, an
                    // iteration that logs more): widen the file rather than lose the run
                    self.widen(new)?;
                }
            }
        }
        let cols = self.columns.as_ref().expect("set above");
        let mut row = Vec::with_capacity(cols.len());
        row.push(step.to_string());
        for c in &cols[1..] {
            let v = metrics.iter().find(|(k, _)| k == c).map(|(_, v)| *v);
            row.push(match v {
                Some(v) if v.is_finite() => format!("{v}"),
                _ => String::new(),
            });
        }
        self.csv.write_record(&row)?;
        self.csv.flush().map_err(io_err(&self.dir))?;
        self.events.scalars(step as i64, metrics)?;
        Ok(())
    }
}

impl MetricsLog {
    /// Rewrites `metrics.csv` with `new` columns appended (empty in the earlier rows) and
    /// continues appending to it.
    fn widen(&mut self, new: Vec<String>) -> Result<(), MetricsError> {
        let path = self.dir.join("metrics.csv");
        self.csv.flush().map_err(io_err(&path))?;
        let mut cols = self.columns.take().unwrap_or_default();
        let mut out = csv::WriterBuilder::new().from_writer(Vec::new());
        let mut header = cols.clone();
        header.extend(new.iter().cloned());
        out.write_record(&header)?;
        let mut r = csv::ReaderBuilder::new().flexible(true).from_path(&path)?;
        for rec in r.records() {
            let rec = rec?;
            let mut row: Vec<&str> = rec.iter().collect();
            row.resize(header.len(), "");
            out.write_record(&row)?;
        }
        let bytes = out.into_inner().map_err(|e| MetricsError::Io {
            path: path.clone(),
            source: e.into_error(),
        })?;
        write_atomic(&path, &bytes)?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(io_err(&path))?;
        self.csv = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(file);
        tracing::info!(columns = ?new, "metrics.csv widened with columns this build logs");
        cols.extend(new);
        self.columns = Some(cols);
        Ok(())
    }
}

/// Keeps the header and the rows whose step is at most `iteration`; no file, nothing to do.
fn drop_rows_after(path: &Path, iteration: u64) -> Result<(), MetricsError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io_err(path)(e)),
    };
    let mut lines = text.lines();
    let mut kept: Vec<&str> = lines.next().into_iter().collect();
    let before = text.lines().count();
    kept.extend(lines.filter(|l| {
        l.split(',')
            .next()
            .and_then(|s| s.parse::<u64>().ok())
            .is_some_and(|step| step <= iteration)
    }));
    if kept.len() < before {
        tracing::warn!(
            dropped = before - kept.len(),
            iteration,
            "metrics rows after the checkpoint dropped"
        );
        let mut out = kept.join("\n");
        out.push('\n');
        write_atomic(path, out.as_bytes())?;
    }
    Ok(())
}

/// Reads a metrics csv back as (column names, rows); empty cells are NaN.
pub fn read_csv(path: &Path) -> Result<(Vec<String>, Vec<Vec<f64>>), MetricsError> {
    let mut r = csv::Reader::from_path(path)?;
    let header = r.headers()?.iter().map(str::to_string).collect();
    let mut rows = Vec::new();
    for rec in r.records() {
        let rec = rec?;
        rows.push(
            rec.iter()
                .map(|c| c.parse::<f64>().unwrap_or(f64::NAN))
                .collect(),
        );
    }
    Ok((header, rows))
}

/// Writes `contents` to `path` atomically and durably ([`mscv_types::durable::write_atomic`]).
pub fn write_atomic(path: &Path, contents: &[u8]) -> Result<(), MetricsError> {
    mscv_types::durable::write_atomic(path, contents).map_err(io_err(path))
}

/// Rewrites the part of a generated document between two marker lines: the text from `begin`
/// through `end` in the file at `path` becomes `block` (which should carry both markers again,
/// so that the next run finds them), and the hand-written rest of the file stays. A file
/// without the markers gets `block` appended; a missing file starts as `template`. Benchmarks
/// use it to refresh their section of a doc in place. Written atomically.
pub fn replace_marked_block(
    path: &Path,
    begin: &str,
    end: &str,
    block: &str,
    template: &str,
) -> Result<(), MetricsError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => template.to_string(),
        Err(e) => return Err(io_err(path)(e)),
    };
    let text = match (text.find(begin), text.find(end)) {
        (Some(b), Some(e)) if b < e => {
            format!("{}{block}{}", &text[..b], &text[e + end.len()..])
        }
        _ => format!("{}\n{block}\n", text.trim_end()),
    };
    write_atomic(path, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_marked_block_is_replaced_in_place_and_the_rest_kept() {
        let (_tmp, d) = tempdir("marked");
        let p = d.join("doc.md");
        let (b, e) = ("<!-- x:begin -->", "<!-- x:end -->");
        let block = |n: u32| format!("{b}\nrun {n}\n{e}");
        replace_marked_block(&p, b, e, &block(1), "# Doc\n").unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            format!("# Doc\n{}\n", block(1))
        );
        let with_tail = format!("# Doc\nintro\n{}\nhand-written tail\n", block(1));
        std::fs::write(&p, &with_tail).unwrap();
        replace_marked_block(&p, b, e, &block(2), "unused").unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            format!("# Doc\nintro\n{}\nhand-written tail\n", block(2))
        );
    }

    /// A folder of the test's own (removed when the guard drops, failed or not) and the path
    /// `name` in it, not yet created.
    fn tempdir(name: &str) -> (tempfile::TempDir, PathBuf) {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path().join(name);
        (tmp, d)
    }

    #[test]
    fn csv_rows_follow_the_first_rows_columns() {
        let (_tmp, d) = tempdir("csv");
        let mut log = MetricsLog::create(&d, false).unwrap();
        log.log(0, &[("a", 1.0), ("b", 2.0)]).unwrap();
        log.log(1, &[("b", 3.0), ("a", f64::NAN)]).unwrap();
        drop(log);
        let (h, rows) = read_csv(&d.join("metrics.csv")).unwrap();
        assert_eq!(h, vec!["step", "a", "b"]);
        assert_eq!(rows[0], vec![0.0, 1.0, 2.0]);
        assert!(rows[1][1].is_nan());
        assert_eq!(rows[1][2], 3.0);
        // a resumed run appends under the same header
        let mut log = MetricsLog::create(&d, true).unwrap();
        log.log(2, &[("a", 5.0), ("b", 6.0)]).unwrap();
        drop(log);
        let (_, rows) = read_csv(&d.join("metrics.csv")).unwrap();
        assert_eq!(rows.len(), 3);
        // resumed from a checkpoint at step 1: the row of step 2 is logged again, once
        let mut log = MetricsLog::resume(&d, 1).unwrap();
        log.log(2, &[("a", 7.0), ("b", 8.0)]).unwrap();
        log.log(3, &[("a", 9.0), ("b", 10.0)]).unwrap();
        drop(log);
        let (_, rows) = read_csv(&d.join("metrics.csv")).unwrap();
        let steps: Vec<f64> = rows.iter().map(|r| r[0]).collect();
        assert_eq!(steps, [0.0, 1.0, 2.0, 3.0]);
        assert_eq!(rows[2][1], 7.0);
        // a newer build resuming logs a metric the file lacks: the file widens, nothing lost
        let mut log = MetricsLog::resume(&d, 3).unwrap();
        log.log(4, &[("a", 1.0), ("b", 2.0), ("c", 3.0)]).unwrap();
        log.log(5, &[("a", 1.5), ("b", 2.5), ("c", 3.5)]).unwrap();
        drop(log);
        let (h, rows) = read_csv(&d.join("metrics.csv")).unwrap();
        assert_eq!(h, vec!["step", "a", "b", "c"]);
        let steps: Vec<f64> = rows.iter().map(|r| r[0]).collect();
        assert_eq!(steps, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert!(rows[3][3].is_nan());
        assert_eq!(rows[5][3], 3.5);
    }

    /// Every scalar step across the directory's event files, sorted.
    fn event_steps(d: &Path) -> Vec<i64> {
        let mut steps = Vec::new();
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("events.out")
            {
                steps.extend(
                    tfevents::read_events(&p)
                        .unwrap()
                        .into_iter()
                        .filter(|e| e.summary.is_some())
                        .map(|e| e.step),
                );
            }
        }
        steps.sort();
        steps
    }

    #[test]
    fn a_resume_leaves_each_step_once_in_the_event_files() {
        let (_tmp, d) = tempdir("events");
        let mut log = MetricsLog::create(&d, false).unwrap();
        for s in 1..=5 {
            log.log(s, &[("a", s as f64)]).unwrap();
        }
        drop(log);
        // a writer killed mid-record leaves a torn tail
        let file = std::fs::read_dir(&d)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.to_string_lossy().contains("events.out"))
            .unwrap();
        let mut bytes = std::fs::read(&file).unwrap();
        bytes.extend_from_slice(&[7, 0, 0, 0, 0, 0, 0, 0, 1, 2]);
        std::fs::write(&file, &bytes).unwrap();
        let mut log = MetricsLog::resume(&d, 3).unwrap();
        for s in 4..=6 {
            log.log(s, &[("a", s as f64)]).unwrap();
        }
        drop(log);
        assert_eq!(event_steps(&d), vec![1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn atomic_write_replaces_the_whole_file() {
        let (_tmp, d) = tempdir("atomic");
        let p = d.join("x.bin");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        assert_eq!(std::fs::read_dir(&d).unwrap().count(), 1);
    }
}

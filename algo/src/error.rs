//! The crate's one error type. Every variant is a condition a caller handles differently.

use mscv_types::DataError;

/// Why an operation of this crate failed. Updates that fail leave every weight unchanged.
#[derive(Debug, thiserror::Error)]
pub enum AlgoError {
    /// A configuration value is out of range; `field` is its dotted path.
    #[error("invalid config: {field}: {reason}")]
    InvalidConfig { field: &'static str, reason: String },
    /// An input has the wrong size for the networks it meets.
    #[error("bad shape: {what} has {got} values, expected {expected}")]
    BadShape {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    /// The input holds no steps (or windows, or transitions).
    #[error("empty input: {0}")]
    Empty(&'static str),
    /// The input data failed its own validation (shape, finiteness).
    #[error("bad data: {0}")]
    Data(#[from] DataError),
    /// Networks that must share a dtype do not.
    #[error("dtype mismatch: {0}")]
    DType(String),
    /// An on-policy batch acted by another policy version than the one being updated.
    #[error("stale batch: acted by policy version {got}, learner is at {expected}")]
    StaleBatch { got: u64, expected: u64 },
    /// A loss, gradient or step came out NaN or infinite; the update was refused.
    #[error("non-finite {what}: update refused")]
    NonFinite { what: &'static str },
    /// The exact model (`mscv.model = "exact"`, the task's simulator) could not step.
    #[error("exact model: {0}")]
    Simulator(String),
    /// Bytes that are not a readable snapshot: truncated, bit-flipped, not safetensors.
    #[error("corrupt snapshot: {0}")]
    CorruptSnapshot(String),
    /// A readable snapshot of the wrong kind, format or shape for what loads it.
    #[error("snapshot mismatch: {0}")]
    SnapshotMismatch(String),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    /// An error inside the tensor library; a bug if it ever shows.
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
}

pub type Result<T, E = AlgoError> = std::result::Result<T, E>;

/// [`AlgoError::BadShape`] for the first `(what, got, expected)` whose sizes differ.
pub(crate) fn check_shapes(shapes: &[(&'static str, usize, usize)]) -> Result<()> {
    for &(what, got, expected) in shapes {
        if got != expected {
            return Err(AlgoError::BadShape {
                what,
                got,
                expected,
            });
        }
    }
    Ok(())
}

/// Refuses a value that is not finite.
pub(crate) fn ensure_finite(what: &'static str, x: f64) -> Result<f64> {
    if x.is_finite() {
        Ok(x)
    } else {
        Err(AlgoError::NonFinite { what })
    }
}

/// Refuses a slice with a non-finite entry.
pub(crate) fn ensure_all_finite<T: Copy + Into<f64>>(what: &'static str, xs: &[T]) -> Result<()> {
    if xs.iter().all(|&x| x.into().is_finite()) {
        Ok(())
    } else {
        Err(AlgoError::NonFinite { what })
    }
}

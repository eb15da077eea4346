//! The compression codecs tonic offers for `Insert`, on real segments in this process: the
//! encoded size and the time to compress and decompress one segment's message.
//!
//! Measured without a network or a second process, so that the report can put each codec's
//! CPU cost beside the bytes it saves.

use std::time::{Duration, Instant};

use mscv_proto::client::Compression;
use mscv_proto::v1;
use mscv_types::Segment;

use crate::Error;

/// One codec on the real segments, measured in this process: encoded bytes, and the time to
/// compress and decompress one segment's message at the level tonic uses.
pub(crate) struct Codec {
    pub(crate) name: Compression,
    pub(crate) bytes: f64,
    pub(crate) compress_us: f64,
    pub(crate) decompress_us: f64,
}

pub(crate) fn codec_costs(pool: &[Segment]) -> Result<Vec<Codec>, Error> {
    use prost::Message;
    use std::io::{Read, Write};
    let messages: Vec<Vec<u8>> = pool
        .iter()
        .map(|s| v1::Segment::from(s).encode_to_vec())
        .collect();
    let plain = messages.iter().map(Vec::len).sum::<usize>() as f64 / messages.len() as f64;
    let mut out = vec![Codec {
        name: Compression::None,
        bytes: plain,
        compress_us: 0.0,
        decompress_us: 0.0,
    }];
    for name in [Compression::Gzip, Compression::Zstd] {
        let compress = |m: &[u8]| -> std::io::Result<Vec<u8>> {
            match name {
                // tonic's levels: gzip 6, zstd's default (3)
                Compression::Gzip => {
                    let mut e =
                        flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::new(6));
                    e.write_all(m)?;
                    e.finish()
                }
                _ => zstd::encode_all(m, zstd::DEFAULT_COMPRESSION_LEVEL),
            }
        };
        let decompress = |c: &[u8]| -> std::io::Result<Vec<u8>> {
            match name {
                Compression::Gzip => {
                    let mut v = Vec::new();
                    flate2::read::GzDecoder::new(c).read_to_end(&mut v)?;
                    Ok(v)
                }
                _ => zstd::decode_all(c),
            }
        };
        let (mut bytes, mut n, mut c_ns, mut d_ns) = (0usize, 0usize, 0u128, 0u128);
        let start = Instant::now();
        while n < messages.len() || start.elapsed() < Duration::from_millis(300) {
            let m = &messages[n % messages.len()];
            let t = Instant::now();
            let c = compress(m)?;
            c_ns += t.elapsed().as_nanos();
            let t = Instant::now();
            let d = decompress(&c)?;
            d_ns += t.elapsed().as_nanos();
            if d != *m {
                return Err(format!("{name} did not round-trip").into());
            }
            bytes += c.len();
            n += 1;
        }
        out.push(Codec {
            name,
            bytes: bytes as f64 / n as f64,
            compress_us: c_ns as f64 / n as f64 / 1e3,
            decompress_us: d_ns as f64 / n as f64 / 1e3,
        });
    }
    Ok(out)
}

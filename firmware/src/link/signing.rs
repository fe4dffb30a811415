//! MAVLink 2 message signing (<https://mavlink.io/en/guide/message_signing.html>) for the
//! core: a [`FrameSigning`] that admits only frames with a valid signature and a fresh
//! timestamp, and signs what it sends, with fixed-capacity replay state and no allocation.
//!
//! Written here because rust-mavlink 0.21's signing (`SigningData`) needs std (a `HashMap`,
//! a `Mutex`, the system time) and its `std` feature cannot be built with the `embedded` one
//! the `no_std` core uses; the SHA-256 is RustCrypto's `sha2`, the CRC rust-mavlink's.

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, Message};
use sha2::{Digest, Sha256};

use super::frame::{CRC_LEN, FrameSigning, HEADER_LEN, IFLAG_SIGNED, LinkError, SIGNATURE_LEN, encode};

/// Bytes of a signing key.
pub const KEY_LEN: usize = 32;
/// Bytes of a signature's value (the first 48 bits of the SHA-256).
const VALUE_LEN: usize = 6;
/// A new stream may start at most this far behind the newest timestamp seen (one minute, in
/// the signature's 10 µs units).
pub const NEW_STREAM_SLACK: u64 = 60 * 100_000;
/// Streams (link, system, component) whose last timestamp is remembered.
pub const STREAMS: usize = 16;
/// 2015-01-01T00:00:00Z, the signature timestamp's epoch, in Unix seconds.
const EPOCH_2015_UNIX_S: u64 = 1_420_070_400;

/// A signed link: incoming frames must carry a valid signature from `key` with a
/// timestamp newer than their stream's last (unsigned frames are refused); outgoing frames
/// are signed on `link_id`.
pub struct SignedLink {
    key: [u8; KEY_LEN],
    link_id: u8,
    /// The newest timestamp known: the host's clock, what was seen, what was sent.
    now: u64,
    streams: heapless::LinearMap<(u8, u8, u8), u64, STREAMS>,
    /// The newest timestamp of a stream evicted from `streams`: a stream not in the map
    /// must be newer, so that a forgotten stream's frames cannot be replayed as a new one.
    forgotten: u64,
    refused: u32,
    /// The host's wall clock, read before every check and signature ([`Self::with_clock`]).
    clock: Option<fn() -> u64>,
}

impl SignedLink {
    /// A link signed with `key`; what it sends carries `link_id`.
    pub fn new(key: [u8; KEY_LEN], link_id: u8) -> Self {
        SignedLink { key, link_id, now: 0, streams: heapless::LinearMap::new(), forgotten: 0, refused: 0, clock: None }
    }

    /// The link reading `clock` (signature timestamps, e.g. [`wall_timestamp`]) before every
    /// frame it checks or signs, so that its stamps follow the host's wall clock: a peer
    /// refuses a new stream more than a minute behind its own.
    pub fn with_clock(mut self, clock: fn() -> u64) -> Self {
        self.clock = Some(clock);
        self
    }

    fn tick(&mut self) {
        if let Some(c) = self.clock {
            self.set_time(c());
        }
    }

    /// Move the link's clock up to `timestamp` (never back). A host gives the link its wall
    /// clock ([`Self::with_clock`]); without one the clock is the newest timestamp seen or
    /// sent, and what is set here.
    pub fn set_time(&mut self, timestamp: u64) {
        self.now = self.now.max(timestamp);
    }

    /// Frames refused so far (unsigned, bad signature or stale).
    pub fn refused(&self) -> u32 {
        self.refused
    }

    /// The signature value of `signed` (a whole signed frame, value last) under `key`.
    fn value(key: &[u8; KEY_LEN], signed: &[u8]) -> [u8; VALUE_LEN] {
        let mut h = Sha256::new();
        h.update(key);
        h.update(&signed[..signed.len() - VALUE_LEN]);
        let d = h.finalize();
        let mut v = [0u8; VALUE_LEN];
        v.copy_from_slice(&d[..VALUE_LEN]);
        v
    }

    fn check(&mut self, bytes: &[u8]) -> bool {
        let n = bytes.len();
        if bytes.get(2).is_none_or(|f| f & IFLAG_SIGNED == 0) || n < HEADER_LEN + CRC_LEN + SIGNATURE_LEN {
            return false;
        }
        let sig = &bytes[n - SIGNATURE_LEN..];
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&sig[1..7]);
        let timestamp = u64::from_le_bytes(ts);
        // Constant-time enough: a 48-bit value compared whole, not byte by byte with early exit.
        let want = Self::value(&self.key, bytes);
        let diff = want.iter().zip(&sig[7..]).fold(0u8, |acc, (a, b)| acc | (a ^ b));
        if diff != 0 {
            return false;
        }
        let stream = (sig[0], bytes[5], bytes[6]);
        match self.streams.get(&stream) {
            Some(&last) if timestamp <= last => return false,
            None if timestamp.saturating_add(NEW_STREAM_SLACK) < self.now || timestamp <= self.forgotten => {
                return false;
            }
            _ => {}
        }
        if self.streams.insert(stream, timestamp).is_err() {
            // Full: the stream heard from longest ago makes room (only key holders get here).
            if let Some((oldest, t)) = self.streams.iter().min_by_key(|(_, t)| **t).map(|(k, t)| (*k, *t)) {
                self.streams.remove(&oldest);
                self.forgotten = self.forgotten.max(t);
            }
            let _ = self.streams.insert(stream, timestamp);
        }
        self.now = self.now.max(timestamp);
        true
    }
}

/// The signature timestamp (10 µs units since 2015-01-01) of a Unix time in microseconds.
pub fn timestamp_of_unix_us(unix_us: u64) -> u64 {
    unix_us.saturating_sub(EPOCH_2015_UNIX_S * 1_000_000) / 10
}

impl FrameSigning for SignedLink {
    fn admit(&mut self, raw: &MAVLinkV2MessageRaw) -> bool {
        self.tick();
        let ok = self.check(raw.raw_bytes());
        if !ok {
            self.refused = self.refused.saturating_add(1);
        }
        ok
    }

    fn encode(&mut self, header: MavHeader, msg: &MavMessage, out: &mut [u8]) -> Result<usize, LinkError> {
        self.tick();
        let n = encode(header, msg, out)?;
        let total = n + SIGNATURE_LEN;
        let frame = out.get_mut(..total).ok_or(LinkError::BufferTooSmall)?;
        // The flag is under the CRC: set it, then checksum again.
        frame[2] |= IFLAG_SIGNED;
        let crc = mavlink::calculate_crc(&frame[1..n - CRC_LEN], MavMessage::extra_crc(msg.message_id()));
        frame[n - CRC_LEN..n].copy_from_slice(&crc.to_le_bytes());
        self.now = self.now.saturating_add(1);
        frame[n] = self.link_id;
        frame[n + 1..n + 7].copy_from_slice(&self.now.to_le_bytes()[..6]);
        let v = Self::value(&self.key, frame);
        frame[n + 7..].copy_from_slice(&v);
        Ok(total)
    }
}

/// Why a signing key was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyError {
    /// Not 64 hexadecimal digits.
    NotHex,
}

impl core::fmt::Display for KeyError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "a signing key is {} hexadecimal digits ({KEY_LEN} bytes)", 2 * KEY_LEN)
    }
}

impl core::error::Error for KeyError {}

/// A key from its 64 hexadecimal digits (surrounding ASCII whitespace allowed).
pub fn parse_key(text: &[u8]) -> Result<[u8; KEY_LEN], KeyError> {
    let hex = text.trim_ascii();
    if hex.len() != 2 * KEY_LEN {
        return Err(KeyError::NotHex);
    }
    let digit = |b: u8| (b as char).to_digit(16).map(|d| d as u8).ok_or(KeyError::NotHex);
    let mut key = [0u8; KEY_LEN];
    for (k, pair) in key.iter_mut().zip(hex.chunks_exact(2)) {
        *k = digit(pair[0])? << 4 | digit(pair[1])?;
    }
    Ok(key)
}

/// The most bytes a key file may hold (the key, whitespace, a newline).
#[cfg(feature = "std")]
const KEY_FILE_MAX: u64 = 256;

/// Read a key file: the 32-byte key as 64 hexadecimal digits, surrounding whitespace
/// allowed (make one with `head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > key`; the
/// same key, as bytes, is pymavlink's `setup_signing` key). A clear error names the file
/// and what is wrong.
#[cfg(feature = "std")]
pub fn read_key_file(path: &std::path::Path) -> Result<[u8; KEY_LEN], std::io::Error> {
    use std::io::Read;
    let mut text = Vec::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(KEY_FILE_MAX + 1).read_to_end(&mut text))
        .map_err(|e| std::io::Error::new(e.kind(), format!("signing key {}: {e}", path.display())))?;
    if text.len() as u64 > KEY_FILE_MAX {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("signing key {}: longer than a key file ({KEY_FILE_MAX} bytes)", path.display()),
        ));
    }
    parse_key(&text).map_err(|e| {
        std::io::Error::new(std::io::ErrorKind::InvalidData, format!("signing key {}: {e}", path.display()))
    })
}

/// A link signed when there is a key and unsigned when there is none.
impl FrameSigning for Option<SignedLink> {
    fn admit(&mut self, raw: &MAVLinkV2MessageRaw) -> bool {
        self.as_mut().is_none_or(|s| s.admit(raw))
    }

    fn encode(&mut self, header: MavHeader, msg: &MavMessage, out: &mut [u8]) -> Result<usize, LinkError> {
        match self {
            Some(s) => s.encode(header, msg, out),
            None => encode(header, msg, out),
        }
    }
}

/// The signature timestamp of the system clock now (replay protection needs the clock to
/// move forward across restarts, which a monotonic clock does not).
#[cfg(feature = "std")]
pub fn wall_timestamp() -> u64 {
    let us = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_micros());
    timestamp_of_unix_us(us.min(u64::MAX as u128) as u64)
}

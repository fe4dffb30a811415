//! MAVLink 2 framing: an incremental, fixed-buffer parser for byte streams (serial lines and
//! UDP datagrams alike) and an encoder with a per-endpoint sequence counter.
//!
//! Written here because rust-mavlink 0.21 has no public incremental decoder for `no_std`
//! byte streams; CRC checking and message decoding are rust-mavlink's
//! (`MAVLinkV2MessageRaw`, `MavMessage::parse`).

use core::fmt;

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

/// MAVLink 2 start-of-frame marker.
pub const STX: u8 = 0xFD;
/// Bytes before the payload: STX + 9 header bytes.
pub const HEADER_LEN: usize = 10;
/// CRC length.
pub const CRC_LEN: usize = 2;
/// Signature length of a signed frame.
pub const SIGNATURE_LEN: usize = 13;
/// Incompatibility flag: the frame is signed.
pub const IFLAG_SIGNED: u8 = 0x01;
/// Largest frame this parser accepts: header, 255-byte payload, CRC, signature.
pub const MAX_FRAME: usize = HEADER_LEN + 255 + CRC_LEN + SIGNATURE_LEN;

/// Why a frame was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkError {
    /// The CRC did not match.
    BadCrc,
    /// The message id is not in the common dialect.
    UnknownMessage(u32),
    /// CRC fine, but the payload does not decode (e.g. an invalid enum value).
    Malformed(u32),
    /// Incompatibility flags this parser does not support.
    UnsupportedFlags(u8),
    /// The output buffer is too small for the encoded frame.
    BufferTooSmall,
    /// The link requires MAVLink 2 signing and the frame is unsigned, badly signed or a
    /// replay (its timestamp is not newer than its stream's last).
    BadSignature(u32),
}

impl fmt::Display for LinkError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LinkError::BadCrc => write!(f, "MAVLink frame with bad CRC"),
            LinkError::UnknownMessage(id) => write!(f, "unknown MAVLink message id {id}"),
            LinkError::Malformed(id) => write!(f, "MAVLink message {id} does not decode"),
            LinkError::UnsupportedFlags(x) => write!(f, "unsupported MAVLink incompat flags 0x{x:02x}"),
            LinkError::BufferTooSmall => write!(f, "output buffer too small for a MAVLink frame"),
            LinkError::BadSignature(id) => {
                write!(f, "MAVLink message {id} refused: unsigned, badly signed or replayed on a signed link")
            }
        }
    }
}

impl core::error::Error for LinkError {}

/// Counters of what the parser saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkStats {
    /// Frames decoded.
    pub frames: u32,
    /// Frames with a bad CRC.
    pub bad_crc: u32,
    /// Frames with an unknown message id.
    pub unknown_message: u32,
    /// Frames whose payload did not decode.
    pub malformed: u32,
    /// Frames with unsupported incompat flags.
    pub unsupported_flags: u32,
    /// Bytes skipped while looking for a start marker.
    pub skipped_bytes: u32,
    /// Frames refused by the link's signing policy.
    pub bad_signature: u32,
}

/// A link's MAVLink 2 signing policy: which CRC-valid frames are admitted, and how outgoing
/// frames are encoded. [`Unsigned`] admits everything and signs nothing;
/// [`SignedLink`](crate::link::signing::SignedLink) verifies and signs with a key.
pub trait FrameSigning {
    /// Whether the frame `raw`, its CRC already checked, may be decoded.
    fn admit(&mut self, raw: &MAVLinkV2MessageRaw) -> bool;
    /// Encode `msg` with `header` into `out` (signed, where the policy signs); the length.
    fn encode(&mut self, header: MavHeader, msg: &MavMessage, out: &mut [u8]) -> Result<usize, LinkError> {
        encode(header, msg, out)
    }
}

/// No signing: every frame admitted, none signed (a link without a key).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Unsigned;

impl FrameSigning for Unsigned {
    fn admit(&mut self, _: &MAVLinkV2MessageRaw) -> bool {
        true
    }
}

/// A decoded message with its header.
pub type Received = (MavHeader, MavMessage);

/// Incremental MAVLink 2 parser with a fixed buffer. Feed it bytes in any chunking; it calls
/// back once per frame (decoded or rejected) and resynchronises after garbage.
pub struct FrameParser {
    buf: [u8; MAX_FRAME],
    len: usize,
    stats: LinkStats,
}

impl Default for FrameParser {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameParser {
    /// An empty parser.
    pub const fn new() -> Self {
        FrameParser {
            buf: [0; MAX_FRAME],
            len: 0,
            stats: LinkStats {
                frames: 0,
                bad_crc: 0,
                unknown_message: 0,
                malformed: 0,
                unsupported_flags: 0,
                skipped_bytes: 0,
                bad_signature: 0,
            },
        }
    }

    /// What the parser has seen so far.
    pub fn stats(&self) -> LinkStats {
        self.stats
    }

    /// Feed bytes; `on_frame` is called for every complete frame.
    pub fn feed(&mut self, bytes: &[u8], on_frame: impl FnMut(Result<Received, LinkError>)) {
        self.feed_with(bytes, &mut Unsigned, on_frame)
    }

    /// [`Self::feed`] on a link with the signing policy `signing`: frames it does not admit
    /// come back as [`LinkError::BadSignature`].
    pub fn feed_with(
        &mut self,
        bytes: &[u8],
        signing: &mut dyn FrameSigning,
        mut on_frame: impl FnMut(Result<Received, LinkError>),
    ) {
        for &b in bytes {
            if self.len == 0 && b != STX {
                self.stats.skipped_bytes = self.stats.skipped_bytes.saturating_add(1);
                continue;
            }
            self.buf[self.len] = b;
            self.len += 1;
            while let Some(ev) = self.step(signing) {
                on_frame(ev);
            }
        }
    }

    /// Total frame length implied by the buffered header, or `None` if the header is not
    /// complete yet.
    fn frame_len(&self) -> Option<Result<usize, LinkError>> {
        if self.len < HEADER_LEN {
            return None;
        }
        let flags = self.buf[2];
        if flags & !IFLAG_SIGNED != 0 {
            return Some(Err(LinkError::UnsupportedFlags(flags)));
        }
        let sig = if flags & IFLAG_SIGNED != 0 { SIGNATURE_LEN } else { 0 };
        Some(Ok(HEADER_LEN + self.buf[1] as usize + CRC_LEN + sig))
    }

    /// Process the buffer: returns an event when a frame completed or was rejected.
    fn step(&mut self, signing: &mut dyn FrameSigning) -> Option<Result<Received, LinkError>> {
        let need = match self.frame_len()? {
            Ok(n) => n,
            Err(e) => {
                self.stats.unsupported_flags = self.stats.unsupported_flags.saturating_add(1);
                self.resync();
                return Some(Err(e));
            }
        };
        if self.len < need {
            return None;
        }
        let result = self.decode(need, signing);
        match result {
            Ok(_) => {
                self.stats.frames = self.stats.frames.saturating_add(1);
                self.consume(need);
            }
            Err(e) => {
                let c = match e {
                    LinkError::BadCrc => &mut self.stats.bad_crc,
                    LinkError::BadSignature(_) => &mut self.stats.bad_signature,
                    LinkError::UnknownMessage(_) => &mut self.stats.unknown_message,
                    _ => &mut self.stats.malformed,
                };
                *c = c.saturating_add(1);
                match e {
                    // The CRC held, so the length is the sender's: drop exactly this frame. A
                    // resync inside it would read a 0xFD in its payload as a frame start and
                    // could swallow the good frame behind it (found by fuzzing).
                    LinkError::Malformed(_) | LinkError::BadSignature(_) => self.consume(need),
                    // No CRC to trust (or it failed): the length may be garbage.
                    _ => self.resync(),
                }
            }
        }
        Some(result)
    }

    /// Drop the frame of `n` bytes at the start of the buffer; after a resync the buffer may
    /// hold bytes past it, which are kept.
    fn consume(&mut self, n: usize) {
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
    }

    /// Drop the current start marker and restart at the next marker inside the buffer, so a
    /// real frame hidden behind a false start is not lost.
    fn resync(&mut self) {
        let next = self.buf[1..self.len].iter().position(|&b| b == STX).map(|i| i + 1);
        match next {
            Some(i) => {
                self.stats.skipped_bytes = self.stats.skipped_bytes.saturating_add(i as u32);
                self.buf.copy_within(i..self.len, 0);
                self.len -= i;
            }
            None => {
                self.stats.skipped_bytes = self.stats.skipped_bytes.saturating_add(self.len as u32);
                self.len = 0;
            }
        }
    }

    fn decode(&self, n: usize, signing: &mut dyn FrameSigning) -> Result<Received, LinkError> {
        let mut bytes = [0u8; mavlink::consts::MAX_FRAME_SIZE];
        bytes[..n].copy_from_slice(&self.buf[..n]);
        let raw = MAVLinkV2MessageRaw::from_bytes_unparsed(bytes);
        let id = raw.message_id();
        if !raw.has_valid_crc::<MavMessage>() {
            // An id outside the dialect has no CRC extra, so its CRC cannot match.
            return Err(if MavMessage::default_message_from_id(id).is_none() {
                LinkError::UnknownMessage(id)
            } else {
                LinkError::BadCrc
            });
        }
        if !signing.admit(&raw) {
            return Err(LinkError::BadSignature(id));
        }
        let header =
            MavHeader { system_id: raw.system_id(), component_id: raw.component_id(), sequence: raw.sequence() };
        MavMessage::parse(MavlinkVersion::V2, id, raw.payload())
            .map(|m| (header, m))
            .map_err(|_| LinkError::Malformed(id))
    }
}

/// One MAVLink endpoint: its ids and the sequence counter of what it sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Endpoint {
    /// System id.
    pub system_id: u8,
    /// Component id.
    pub component_id: u8,
    sequence: u8,
}

impl Endpoint {
    /// An endpoint with the given ids.
    pub const fn new(system_id: u8, component_id: u8) -> Self {
        Endpoint { system_id, component_id, sequence: 0 }
    }

    /// Encode `msg` as a MAVLink 2 frame into `out`; returns the frame length.
    pub fn encode(&mut self, msg: &MavMessage, out: &mut [u8]) -> Result<usize, LinkError> {
        self.encode_with(&mut Unsigned, msg, out)
    }

    /// [`Self::encode`] under the signing policy `signing`.
    pub fn encode_with(
        &mut self,
        signing: &mut dyn FrameSigning,
        msg: &MavMessage,
        out: &mut [u8],
    ) -> Result<usize, LinkError> {
        let header =
            MavHeader { system_id: self.system_id as u32, component_id: self.component_id, sequence: self.sequence };
        let n = signing.encode(header, msg, out)?;
        self.sequence = self.sequence.wrapping_add(1);
        Ok(n)
    }
}

/// Encode `msg` with `header` into `out`; returns the frame length.
pub fn encode(header: MavHeader, msg: &MavMessage, out: &mut [u8]) -> Result<usize, LinkError> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(header, msg);
    let bytes = raw.raw_bytes();
    let dst = out.get_mut(..bytes.len()).ok_or(LinkError::BufferTooSmall)?;
    dst.copy_from_slice(bytes);
    Ok(bytes.len())
}

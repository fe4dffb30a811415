//! `mavlink_frames`: the firmware's MAVLink 2 frame parser and rust-mavlink's payload decoder,
//! fed streams built from well-formed frames (a valid CRC, so the bytes reach the decoder),
//! signed frames (valid and forged), corrupted frames and garbage, in any chunking.
//!
//! Checked: no panic; every callback is a frame or a typed error; a decoded message encodes
//! again to a frame that decodes to the same bytes; a stream of nothing but well-formed
//! unsigned frames yields one event per frame and skips no byte.

use arbitrary::{Arbitrary, Unstructured};
use crossroom_firmware::link::frame::{
    CRC_LEN, FrameParser, FrameSigning, HEADER_LEN, IFLAG_SIGNED, LinkError, MAX_FRAME, Received, STX, Unsigned, encode,
};
use crossroom_firmware::link::signing::SignedLink;
use crossroom_firmware::mavlink::dialects::common::MavMessage;
use crossroom_firmware::mavlink::{MavHeader, Message, calculate_crc};
use sha2::{Digest, Sha256};

/// The key of the signed half of the runs.
const KEY: [u8; 32] = [0x5a; 32];

/// Messages the vehicle and the firmware exchange, drawn more often than other ids so the
/// decoder sees their layouts (heartbeat, set mode, param request read/list, param set,
/// attitude, local position, command long/ack, set position target, handshake, encapsulated
/// data, named value float, statustext).
const IDS: [u32; 14] = [0, 11, 20, 21, 23, 30, 32, 76, 77, 84, 130, 131, 251, 253];

/// One piece of the byte stream.
#[derive(Debug, Arbitrary)]
enum Piece {
    /// A frame with a valid CRC for its id.
    Frame(FrameSpec),
    /// A frame with one byte changed after its CRC was computed.
    Corrupt { frame: FrameSpec, at: u16, xor: u8 },
    /// Bytes as they come.
    Raw(Vec<u8>),
}

#[derive(Debug, Arbitrary)]
struct FrameSpec {
    /// Index into [`IDS`] when below its length, otherwise a raw 24-bit id.
    id: u8,
    raw_id: u32,
    system: u8,
    component: u8,
    sequence: u8,
    compat_flags: u8,
    payload: Vec<u8>,
    signature: Signature,
}

#[derive(Debug, Arbitrary)]
enum Signature {
    None,
    /// Signed with [`KEY`] at this timestamp (48 bits).
    Valid {
        link: u8,
        timestamp: u64,
    },
    /// Signed with another key.
    Forged {
        link: u8,
        timestamp: u64,
        key: [u8; 4],
    },
}

#[derive(Debug, Arbitrary)]
struct Input {
    pieces: Vec<Piece>,
    /// Sizes of the chunks the stream is fed in (cycled; 0 means 1).
    chunks: Vec<u8>,
    /// Check signatures with [`KEY`] instead of admitting every frame.
    signed_link: bool,
}

impl FrameSpec {
    fn id(&self) -> u32 {
        IDS.get(self.id as usize).copied().unwrap_or(self.raw_id & 0x00ff_ffff)
    }

    /// The frame's bytes: header, payload (at most 255 bytes), CRC, signature.
    fn bytes(&self) -> Vec<u8> {
        let id = self.id();
        let payload = &self.payload[..self.payload.len().min(255)];
        let signed = !matches!(self.signature, Signature::None);
        let mut f = vec![
            STX,
            payload.len() as u8,
            if signed { IFLAG_SIGNED } else { 0 },
            self.compat_flags,
            self.sequence,
            self.system,
            self.component,
        ];
        f.extend_from_slice(&id.to_le_bytes()[..3]);
        f.extend_from_slice(payload);
        let crc = calculate_crc(&f[1..], MavMessage::extra_crc(id));
        f.extend_from_slice(&crc.to_le_bytes());
        let (link, timestamp, key) = match self.signature {
            Signature::None => return f,
            Signature::Valid { link, timestamp } => (link, timestamp, KEY),
            Signature::Forged { link, timestamp, key } => {
                let mut k = KEY;
                k[..4].copy_from_slice(&key);
                if k == KEY {
                    k[0] ^= 1;
                }
                (link, timestamp, k)
            }
        };
        f.push(link);
        f.extend_from_slice(&timestamp.to_le_bytes()[..6]);
        let mut h = Sha256::new();
        h.update(key);
        h.update(&f);
        f.extend_from_slice(&h.finalize()[..6]);
        f
    }
}

/// One decoded frame's bytes, encoded again.
fn reencode(header: MavHeader, msg: &MavMessage) -> Vec<u8> {
    let mut out = [0u8; MAX_FRAME];
    let n = encode(header, msg, &mut out).expect("a decoded message fits a frame");
    out[..n].to_vec()
}

/// Feed `stream` in `chunks` through a parser with `signing`; every event in order.
fn parse(
    stream: &[u8],
    chunks: &[u8],
    signing: &mut dyn FrameSigning,
) -> (Vec<Result<Received, LinkError>>, FrameParser) {
    let mut parser = FrameParser::new();
    let mut events = Vec::new();
    let mut at = 0;
    let mut k = 0;
    while at < stream.len() {
        let n = chunks.get(k % chunks.len().max(1)).map_or(stream.len(), |&c| (c as usize).max(1));
        let end = (at + n).min(stream.len());
        parser.feed_with(&stream[at..end], signing, |ev| events.push(ev));
        at = end;
        k += 1;
    }
    (events, parser)
}

/// The target.
pub fn run(data: &[u8]) {
    let Ok(input) = Input::arbitrary_take_rest(Unstructured::new(data)) else { return };
    let mut stream = Vec::new();
    for p in &input.pieces {
        match p {
            Piece::Frame(f) => stream.extend(f.bytes()),
            Piece::Corrupt { frame, at, xor } => {
                let mut b = frame.bytes();
                let i = *at as usize % b.len();
                b[i] ^= xor;
                stream.extend(b);
            }
            Piece::Raw(r) => stream.extend_from_slice(r),
        }
    }
    let mut signed = SignedLink::new(KEY, 7);
    let mut unsigned = Unsigned;
    let signing: &mut dyn FrameSigning = if input.signed_link { &mut signed } else { &mut unsigned };
    let (events, parser) = parse(&stream, &input.chunks, signing);

    let stats = parser.stats();
    let decoded = events.iter().filter(|e| e.is_ok()).count();
    assert_eq!(stats.frames as usize, decoded, "the parser counts what it hands out");
    for (header, msg) in events.iter().flatten() {
        // The decoded message survives a second trip through the encoder and the parser.
        let once = reencode(*header, msg);
        assert!(once.len() >= HEADER_LEN + CRC_LEN, "an encoded frame has a header and a CRC");
        let (again, _) = parse(&once, &[], &mut Unsigned);
        assert_eq!(again.len(), 1, "one frame in, one event out: {again:?}");
        let (h2, m2) = again[0].as_ref().expect("a frame the encoder wrote decodes");
        assert_eq!(*h2, *header);
        assert_eq!(m2.message_id(), msg.message_id());
        assert_eq!(reencode(*h2, m2), once, "decode ∘ encode is the identity on encoded frames");
    }

    // Frames of the dialect with valid CRCs, signed or not: each is one event (decoded, or
    // refused as malformed or for its signature) and no byte is skipped, whatever their
    // payloads hold. (An id outside the dialect has no CRC to trust, so neither is its
    // length.)
    let well_formed = |p: &Piece| matches!(p, Piece::Frame(f) if MavMessage::default_message_from_id(f.id()).is_some());
    if input.pieces.iter().all(well_formed) {
        assert_eq!(events.len(), input.pieces.len(), "one event per well-formed frame: {events:?}");
        assert_eq!(stats.skipped_bytes, 0, "no byte of a well-formed stream is skipped");
        assert_eq!(stats.bad_crc + stats.unknown_message + stats.unsupported_flags, 0, "{stats:?}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn heartbeat(signature: Signature) -> FrameSpec {
        FrameSpec {
            id: 0,
            raw_id: 0,
            system: 1,
            component: 1,
            sequence: 9,
            compat_flags: 0,
            payload: vec![0, 0, 0, 0, 2, 12, 0, 4, 3],
            signature,
        }
    }

    /// The builder's frames reach the decoder: a heartbeat with a valid CRC decodes, and
    /// one signed with the key passes the signed link while a forged one does not.
    #[test]
    fn built_frames_pass_the_crc_and_signatures_check() {
        let (events, _) = parse(&heartbeat(Signature::None).bytes(), &[], &mut Unsigned);
        let (h, m) = events[0].as_ref().expect("decodes");
        assert_eq!((h.system_id, h.sequence, m.message_id()), (1, 9, 0));

        let valid = heartbeat(Signature::Valid { link: 3, timestamp: 1_000 }).bytes();
        let (events, _) = parse(&valid, &[], &mut SignedLink::new(KEY, 7));
        assert!(events[0].is_ok(), "{events:?}");
        let forged = heartbeat(Signature::Forged { link: 3, timestamp: 1_000, key: [1, 2, 3, 4] }).bytes();
        let (events, _) = parse(&forged, &[], &mut SignedLink::new(KEY, 7));
        assert!(matches!(events[0], Err(LinkError::BadSignature(0))), "{events:?}");
    }
}

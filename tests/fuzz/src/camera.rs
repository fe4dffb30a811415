//! `camera_frames`: the firmware's camera-frame assembler under any order of handshakes and
//! chunks, checked against a model of what it must hand out.
//!
//! Checked: no panic; a frame is handed out only after an accepted handshake and all of its
//! chunks in order, with exactly the announced size and the chunks' bytes; the completed
//! count equals the frames handed out.

use arbitrary::{Arbitrary, Unstructured};
use crossroom_firmware::link::camera::{CHUNK, DropReason, FrameAssembler, chunk, handshake};
use crossroom_firmware::mavlink::dialects::common::{
    DATA_TRANSMISSION_HANDSHAKE_DATA, ENCAPSULATED_DATA_DATA, MavlinkDataStreamType,
};

/// The assembler's capacity: four chunks, so small frames complete and larger ones are
/// refused as too large.
const CAP: usize = 4 * CHUNK;

#[derive(Debug, Arbitrary)]
enum Op {
    /// A consistent handshake for a `width × height` RGB frame.
    Handshake { width: u8, height: u8 },
    /// A handshake with every field as given.
    RawHandshake { size: u32, width: u16, height: u16, packets: u16, payload: u8, raw8u: bool },
    /// The chunk the model expects next (or chunk `skew` past it), filled from `fill`.
    NextChunk { skew: i8, fill: u8 },
    /// A chunk with any sequence number.
    RawChunk { seqnr: u16, fill: u8 },
}

fn data(fill: u8) -> [u8; CHUNK] {
    core::array::from_fn(|i| fill.wrapping_add(i as u8))
}

/// The model: the frame being received (its announced size, width and height, and the bytes
/// of the chunks accepted so far).
struct Pending {
    size: usize,
    width: u16,
    height: u16,
    bytes: Vec<u8>,
}

/// The target.
pub fn run(data_in: &[u8]) {
    let Ok(ops) = Vec::<Op>::arbitrary_take_rest(Unstructured::new(data_in)) else { return };
    let mut asm = FrameAssembler::<CAP>::new();
    let mut pending: Option<Pending> = None;
    let mut handed_out = 0u32;
    for op in ops {
        match op {
            Op::Handshake { width, height } => {
                let hs = handshake(width as u16, height as u16);
                on_handshake(&mut asm, &hs, &mut pending);
            }
            Op::RawHandshake { size, width, height, packets, payload, raw8u } => {
                let hs = DATA_TRANSMISSION_HANDSHAKE_DATA {
                    size,
                    width,
                    height,
                    packets,
                    payload,
                    jpg_quality: 0,
                    mavtype: if raw8u {
                        MavlinkDataStreamType::MAVLINK_DATA_STREAM_IMG_RAW8U
                    } else {
                        MavlinkDataStreamType::MAVLINK_DATA_STREAM_IMG_PNG
                    },
                };
                on_handshake(&mut asm, &hs, &mut pending);
            }
            Op::NextChunk { skew, fill } => {
                let next = pending.as_ref().map_or(0, |p| p.bytes.len().div_ceil(CHUNK));
                let seqnr = (next as i64 + skew as i64).clamp(0, u16::MAX as i64) as u16;
                let mut c = chunk(&[], seqnr);
                c.data = data(fill);
                handed_out += on_chunk(&mut asm, &c, &mut pending);
            }
            Op::RawChunk { seqnr, fill } => {
                let c = ENCAPSULATED_DATA_DATA { seqnr, data: data(fill) };
                handed_out += on_chunk(&mut asm, &c, &mut pending);
            }
        }
    }
    assert_eq!(asm.counts().completed, handed_out, "the completed count is the frames handed out");
}

fn on_handshake<const C: usize>(
    asm: &mut FrameAssembler<C>,
    hs: &DATA_TRANSMISSION_HANDSHAKE_DATA,
    pending: &mut Option<Pending>,
) {
    let r = asm.on_handshake(hs);
    // Accepted: Ok, or the previous frame reported incomplete while the new one starts.
    let accepted = matches!(r, Ok(()) | Err(DropReason::Incomplete));
    if r == Err(DropReason::Incomplete) {
        assert!(pending.is_some(), "only a frame being received can be incomplete");
    }
    if accepted {
        let size = hs.size as usize;
        assert_eq!(size, hs.width as usize * hs.height as usize * 3, "an accepted handshake is consistent");
        assert!(size > 0 && size <= C, "an accepted frame fits the buffer");
        *pending = Some(Pending { size, width: hs.width, height: hs.height, bytes: Vec::new() });
    } else {
        *pending = None;
    }
}

/// 1 if the chunk completed a frame.
fn on_chunk<const C: usize>(
    asm: &mut FrameAssembler<C>,
    c: &ENCAPSULATED_DATA_DATA,
    pending: &mut Option<Pending>,
) -> u32 {
    let r = asm.on_chunk(c);
    let Some(p) = pending.as_mut() else {
        assert!(!matches!(r, Ok(Some(_))), "no frame without a handshake");
        return 0;
    };
    match r {
        Err(_) => {
            *pending = None;
            0
        }
        Ok(got) => {
            let expected = p.bytes.len() / CHUNK;
            assert_eq!(c.seqnr as usize, expected, "only the next chunk is accepted");
            let n = CHUNK.min(p.size - p.bytes.len());
            p.bytes.extend_from_slice(&c.data[..n]);
            match got {
                None => {
                    assert!(p.bytes.len() < p.size, "the last chunk completes the frame");
                    0
                }
                Some(frame) => {
                    assert_eq!(p.bytes.len(), p.size, "a frame is complete");
                    assert_eq!((frame.width, frame.height), (p.width, p.height));
                    assert_eq!(frame.rgb, &p.bytes[..], "the frame is its chunks' bytes in order");
                    *pending = None;
                    1
                }
            }
        }
    }
}

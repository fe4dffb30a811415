//! Property tests of the firmware link: framing round trips, garbage and mutations never
//! panic or overflow, a valid frame after garbage is still parsed, and camera frames
//! reassemble only when complete and in order.

use crossroom_firmware::link::camera::{self, CHUNK, DropReason, FrameAssembler};
use crossroom_firmware::link::frame::{Endpoint, FrameParser, LinkError, MAX_FRAME};
use crossroom_firmware::link::messages::{self, BodyVelocity};
use crossroom_firmware::mavlink::dialects::common::{MavMessage, MavSeverity};
use proptest::prelude::*;

fn frame_of(msg: &MavMessage, seq_from: &mut Endpoint) -> Vec<u8> {
    let mut out = [0u8; MAX_FRAME];
    let n = seq_from.encode(msg, &mut out).expect("fits");
    out[..n].to_vec()
}

fn parse_all(bytes: &[u8], chunk: usize) -> (Vec<MavMessage>, Vec<LinkError>) {
    let mut p = FrameParser::new();
    let (mut ok, mut bad) = (Vec::new(), Vec::new());
    for c in bytes.chunks(chunk.max(1)) {
        p.feed(c, |r| match r {
            Ok((_, m)) => ok.push(m),
            Err(e) => bad.push(e),
        });
    }
    (ok, bad)
}

fn setpoint_strategy() -> impl Strategy<Value = MavMessage> {
    (any::<u32>(), -5.0f32..5.0, -5.0f32..5.0, -5.0f32..5.0, -3.0f32..3.0)
        .prop_map(|(t, f, r, d, y)| messages::setpoint(t, BodyVelocity { forward: f, right: r, down: d, yaw_rate: y }))
}

/// No event is conjured from bytes that cannot hold it. Every event (a frame or a reject)
/// starts at its own start marker, since the parser's buffer start only moves forward, with
/// at least a whole 10-byte header after it (a header with unknown incompat flags is
/// rejected as soon as it is in); accepted frames never overlap and each takes at least the
/// 12 bytes of an empty MAVLink 2 frame.
fn assert_events_fit(bytes: &[u8], ok: u32, bad: u32) {
    let starts = bytes.iter().enumerate().filter(|&(i, &b)| b == 0xFD && i + 10 <= bytes.len()).count();
    assert!((ok + bad) as usize <= starts, "{} events from {starts} start markers with a header after them", ok + bad);
    assert!(ok as usize * 12 <= bytes.len(), "{ok} frames from {} bytes", bytes.len());
}

#[test]
fn a_header_with_unknown_flags_is_one_reject_from_ten_bytes() {
    // Found by the property test below: the reject comes as soon as the header is in.
    let bytes = [0xFD, 0, 2, 0, 0, 0, 0, 0, 0, 0];
    let mut p = FrameParser::new();
    let (mut ok, mut bad) = (0u32, 0u32);
    for c in bytes.chunks(1) {
        p.feed(c, |r| if r.is_ok() { ok += 1 } else { bad += 1 });
    }
    assert_eq!((ok, bad), (0, 1));
    assert_eq!(p.stats().unsupported_flags, 1);
    assert_events_fit(&bytes, ok, bad);
}

proptest! {
    #[test]
    fn encoded_messages_round_trip_in_any_chunking(
        msgs in proptest::collection::vec(setpoint_strategy(), 1..8),
        chunk in 1usize..300,
    ) {
        let mut ep = Endpoint::new(1, 191);
        let bytes: Vec<u8> = msgs.iter().flat_map(|m| frame_of(m, &mut ep)).collect();
        let (ok, bad) = parse_all(&bytes, chunk);
        prop_assert!(bad.is_empty(), "{bad:?}");
        prop_assert_eq!(ok, msgs);
    }

    #[test]
    fn random_bytes_never_panic_and_every_frame_is_counted(
        bytes in proptest::collection::vec(any::<u8>(), 0..2000),
        chunk in 1usize..64,
    ) {
        let mut p = FrameParser::new();
        let (mut ok, mut bad) = (0u32, 0u32);
        for c in bytes.chunks(chunk) {
            p.feed(c, |r| if r.is_ok() { ok += 1 } else { bad += 1 });
        }
        let s = p.stats();
        // What the parser reports to its caller and what it counts agree.
        prop_assert_eq!(s.frames, ok);
        prop_assert_eq!(s.bad_crc + s.unknown_message + s.malformed + s.unsupported_flags, bad);
        assert_events_fit(&bytes, ok, bad);
        prop_assert!(s.skipped_bytes as usize <= bytes.len());
    }

    #[test]
    fn a_valid_frame_after_garbage_is_parsed(
        garbage in proptest::collection::vec(any::<u8>(), 0..600),
        msg in setpoint_strategy(),
    ) {
        let mut ep = Endpoint::new(1, 191);
        let frame = frame_of(&msg, &mut ep);
        // A full frame's worth of zeros after the garbage lets any false start that swallowed
        // bytes complete and fail before the real frame begins.
        let mut bytes = garbage.clone();
        bytes.extend(std::iter::repeat_n(0u8, MAX_FRAME));
        bytes.extend(&frame);
        let (ok, _) = parse_all(&bytes, 1);
        prop_assert!(ok.last() == Some(&msg), "frame after {} garbage bytes lost", garbage.len());
    }

    #[test]
    fn a_valid_frame_right_after_a_false_start_is_parsed(len in 0u8..=255, msg in setpoint_strategy()) {
        // A lone start marker announcing a long payload directly before a real frame: the
        // parser must resynchronise inside the bytes it buffered.
        let mut ep = Endpoint::new(1, 191);
        let mut bytes = vec![0xFD, len, 0, 0, 1, 1, 0, 0, 0, 0];
        bytes.extend(frame_of(&msg, &mut ep));
        bytes.extend(std::iter::repeat_n(0u8, MAX_FRAME));
        let (ok, _) = parse_all(&bytes, 7);
        prop_assert!(ok.contains(&msg));
    }

    #[test]
    fn mutated_frames_never_panic_and_crc_catches_single_flips(
        msg in setpoint_strategy(),
        pos in any::<prop::sample::Index>(),
        bit in 0u8..8,
    ) {
        let mut ep = Endpoint::new(1, 191);
        let mut frame = frame_of(&msg, &mut ep);
        let i = pos.index(frame.len());
        frame[i] ^= 1 << bit;
        let (ok, _) = parse_all(&frame, 3);
        // A single flipped bit is either caught, or hit a byte the CRC does not cover (the
        // start marker, making the frame invisible): it is never decoded as this message.
        prop_assert!(ok.iter().all(|m| m != &msg) || i == 0 && ok.is_empty());
        prop_assert!(ok.is_empty());
    }

    #[test]
    fn camera_frames_reassemble_only_complete_and_in_order(
        w in 1u16..40, h in 1u16..30,
        ops in proptest::collection::vec(0u8..4, 0..40),
    ) {
        let rgb: Vec<u8> = (0..(w as usize * h as usize * 3)).map(|i| (i * 7 % 251) as u8).collect();
        let hs = camera::handshake(w, h);
        let mut asm: FrameAssembler<{ 40 * 30 * 3 }> = FrameAssembler::new();
        asm.on_handshake(&hs).expect("fits");
        // Deliver chunks in order, but let `ops` skip (1), repeat (2) or restart (3) some.
        let mut seq: u16 = 0;
        let mut completed = 0;
        let mut clean = true;
        for op in ops.iter().copied().chain(std::iter::repeat_n(0, hs.packets as usize)) {
            match op {
                1 => { seq += 1; clean = false; }
                2 if seq > 0 => { let _ = asm.on_chunk(&camera::chunk(&rgb, seq - 1)); clean = false; }
                3 => {
                    let r = asm.on_handshake(&hs);
                    prop_assert!(r.is_ok() || r == Err(DropReason::Incomplete), "{r:?}");
                    seq = 0;
                    clean = true;
                }
                _ => {}
            }
            if seq < hs.packets {
                if let Ok(Some(frame)) = asm.on_chunk(&camera::chunk(&rgb, seq)) {
                    prop_assert!(clean, "a frame with a skipped or repeated chunk completed");
                    prop_assert_eq!(frame.rgb, &rgb[..]);
                    prop_assert_eq!((frame.width, frame.height), (w, h));
                    completed += 1;
                }
                seq += 1;
            }
        }
        prop_assert!(completed <= 1 + ops.iter().filter(|&&o| o == 3).count());
    }
}

#[test]
fn unknown_and_corrupt_frames_are_counted() {
    let mut ep = Endpoint::new(1, 191);
    let good = frame_of(&messages::statustext(MavSeverity::MAV_SEVERITY_INFO, "hello"), &mut ep);
    let mut bad_crc = good.clone();
    let last = bad_crc.len() - 1;
    bad_crc[last] ^= 0xFF;
    let mut unknown = good.clone();
    unknown[7] = 0xEE; // message id low byte → an id outside the dialect
    unknown[8] = 0xEE;
    let mut bytes = Vec::new();
    bytes.extend(&bad_crc);
    bytes.extend(&unknown);
    bytes.extend(b"garbage");
    bytes.extend(&good);
    let mut p = FrameParser::new();
    let mut seen = Vec::new();
    p.feed(&bytes, |r| seen.push(r.map(|(_, m)| m)));
    let s = p.stats();
    assert_eq!(s.frames, 1);
    // Resynchronising inside a rejected frame may find false starts: at least one of each.
    assert!(s.bad_crc >= 1, "{s:?}");
    assert!(s.unknown_message >= 1, "{s:?}");
    assert!(s.skipped_bytes >= 7);
    assert!(matches!(seen.last(), Some(Ok(MavMessage::STATUSTEXT(t))) if messages::text_of(t) == "hello"));
}

#[test]
fn camera_drops_are_counted_by_reason() {
    let rgb = vec![9u8; 20 * 10 * 3];
    let hs = camera::handshake(20, 10);
    let mut asm: FrameAssembler<{ 20 * 10 * 3 }> = FrameAssembler::new();
    assert_eq!(asm.on_chunk(&camera::chunk(&rgb, 0)), Err(DropReason::NoHandshake));
    asm.on_handshake(&hs).expect("fits");
    asm.on_chunk(&camera::chunk(&rgb, 0)).expect("first chunk");
    assert_eq!(asm.on_handshake(&hs), Err(DropReason::Incomplete));
    assert_eq!(asm.on_chunk(&camera::chunk(&rgb, 1)), Err(DropReason::OutOfOrder));
    asm.on_handshake(&hs).expect("fits");
    asm.on_chunk(&camera::chunk(&rgb, 0)).expect("chunk 0");
    assert_eq!(asm.on_chunk(&camera::chunk(&rgb, 0)), Err(DropReason::Duplicate));
    let big = camera::handshake(100, 100);
    assert_eq!(asm.on_handshake(&big), Err(DropReason::TooLarge));
    let mut lying = hs.clone();
    lying.packets += 1;
    assert_eq!(asm.on_handshake(&lying), Err(DropReason::BadHandshake));
    asm.on_handshake(&hs).expect("fits");
    let mut done = None;
    for i in 0..hs.packets {
        if let Some(f) = asm.on_chunk(&camera::chunk(&rgb, i)).expect("in order") {
            done = Some(f.rgb.to_vec());
        }
    }
    assert_eq!(done.as_deref(), Some(&rgb[..]));
    let c = asm.counts();
    assert_eq!(
        (c.completed, c.incomplete, c.out_of_order, c.duplicate, c.too_large, c.bad_handshake),
        (1, 1, 1, 1, 1, 1)
    );
    assert_eq!(hs.packets as usize, (20 * 10 * 3usize).div_ceil(CHUNK));
}

/// A frame of the dialect whose CRC holds but whose payload does not decode (a HEARTBEAT
/// with no such vehicle type) is dropped whole: a 0xFD inside its payload is not taken for
/// the start of a frame that would swallow the good frame behind it (found by fuzzing).
#[test]
fn a_malformed_frame_with_a_false_start_inside_is_dropped_whole() {
    // HEARTBEAT (id 0) payload: custom_mode u32, type 0xFD (no such MAV_TYPE), autopilot
    // 200 (what a false start there would read as its payload length), base_mode, status,
    // version.
    let payload = [0u8, 0, 0, 0, 0xFD, 200, 0, 4, 3];
    let mut malformed = vec![0xFD, payload.len() as u8, 0, 0, 0, 1, 1, 0, 0, 0];
    malformed.extend_from_slice(&payload);
    let crc = crossroom_firmware::mavlink::calculate_crc(&malformed[1..], {
        use crossroom_firmware::mavlink::Message;
        MavMessage::extra_crc(0)
    });
    malformed.extend_from_slice(&crc.to_le_bytes());
    let good = frame_of(&messages::statustext(MavSeverity::MAV_SEVERITY_INFO, "behind"), &mut Endpoint::new(1, 1));
    let mut p = FrameParser::new();
    let mut seen = Vec::new();
    p.feed(&[malformed, good].concat(), |r| seen.push(r.map(|(_, m)| m)));
    assert!(matches!(seen[0], Err(LinkError::Malformed(0))), "{seen:?}");
    assert!(matches!(&seen[1], Ok(MavMessage::STATUSTEXT(t)) if messages::text_of(t) == "behind"), "{seen:?}");
    assert_eq!(seen.len(), 2);
    assert_eq!(p.stats().skipped_bytes, 0, "{:?}", p.stats());
}

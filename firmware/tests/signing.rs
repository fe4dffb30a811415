//! MAVLink 2 message signing in the core: signed frames round trip, and unsigned, badly
//! signed, tampered, replayed and stale frames are refused with `BadSignature`.

use crossroom_firmware::link::frame::{Endpoint, FrameParser, LinkError, MAX_FRAME, Unsigned};
use crossroom_firmware::link::messages::{self, BodyVelocity};
use crossroom_firmware::link::signing::{self, KeyError, NEW_STREAM_SLACK, SignedLink, parse_key};
use crossroom_firmware::mavlink::dialects::common::MavMessage;

const KEY: [u8; 32] = [7; 32];

fn disarm() -> MavMessage {
    messages::setpoint(5, BodyVelocity { forward: 0.5, right: 0.0, down: 0.0, yaw_rate: 0.1 })
}

fn signed(link: &mut SignedLink, ep: &mut Endpoint, msg: &MavMessage) -> Vec<u8> {
    let mut out = [0u8; MAX_FRAME];
    let n = ep.encode_with(link, msg, &mut out).expect("fits");
    out[..n].to_vec()
}

fn receive(link: &mut SignedLink, bytes: &[u8]) -> (Vec<MavMessage>, Vec<LinkError>, FrameParser) {
    let mut p = FrameParser::new();
    let (mut ok, mut bad) = (Vec::new(), Vec::new());
    p.feed_with(bytes, link, |r| match r {
        Ok((_, m)) => ok.push(m),
        Err(e) => bad.push(e),
    });
    (ok, bad, p)
}

#[test]
fn a_signed_frame_from_the_same_key_is_admitted_and_decodes() {
    let (mut tx, mut rx) = (SignedLink::new(KEY, 3), SignedLink::new(KEY, 0));
    let mut ep = Endpoint::new(200, 190);
    let bytes = signed(&mut tx, &mut ep, &disarm());
    assert_eq!(bytes[2] & 1, 1, "the signed flag");
    let (ok, bad, p) = receive(&mut rx, &bytes);
    assert_eq!((ok, bad), (vec![disarm()], vec![]));
    assert_eq!(p.stats().frames, 1);
    // Every frame sent is newer than the last: a stream of them is admitted in order.
    let more: Vec<u8> = (0..5).flat_map(|_| signed(&mut tx, &mut ep, &disarm())).collect();
    assert_eq!(receive(&mut rx, &more).0.len(), 5);
}

#[test]
fn unsigned_badly_signed_tampered_and_replayed_frames_are_refused() {
    let mut ep = Endpoint::new(201, 190);
    let mut rx = SignedLink::new(KEY, 0);
    // Unsigned.
    let mut out = [0u8; MAX_FRAME];
    let n = ep.encode_with(&mut Unsigned, &disarm(), &mut out).expect("fits");
    let (ok, bad, p) = receive(&mut rx, &out[..n]);
    assert!(ok.is_empty() && matches!(bad[..], [LinkError::BadSignature(_)]), "{bad:?}");
    assert_eq!(p.stats().bad_signature, 1);
    // Signed with another key.
    let bytes = signed(&mut SignedLink::new([8; 32], 0), &mut ep, &disarm());
    assert!(receive(&mut rx, &bytes).0.is_empty());
    // A payload byte changed and the CRC made good again: the signature no longer matches.
    let mut tx = SignedLink::new(KEY, 0);
    let good = signed(&mut tx, &mut ep, &disarm());
    let mut bad_bytes = good.clone();
    bad_bytes[12] ^= 0x40;
    let n = bad_bytes.len() - 13;
    let crc = crossroom_firmware::mavlink::calculate_crc(&bad_bytes[1..n - 2], {
        use crossroom_firmware::mavlink::Message;
        MavMessage::extra_crc(disarm().message_id())
    });
    bad_bytes[n - 2..n].copy_from_slice(&crc.to_le_bytes());
    let (ok, bad, _) = receive(&mut rx, &bad_bytes);
    assert!(ok.is_empty() && matches!(bad[..], [LinkError::BadSignature(_)]), "tampered: {bad:?}");
    // The genuine frame once, then its replay.
    assert_eq!(receive(&mut rx, &good).0.len(), 1);
    let (ok, bad, _) = receive(&mut rx, &good);
    assert!(ok.is_empty() && matches!(bad[..], [LinkError::BadSignature(_)]), "replayed: {bad:?}");
    assert_eq!(rx.refused(), 4);
}

#[test]
fn a_new_stream_more_than_a_minute_old_is_refused() {
    let now = signing::timestamp_of_unix_us(1_800_000_000_000_000);
    let mut rx = SignedLink::new(KEY, 0);
    rx.set_time(now);
    // A sender whose clock is two minutes behind.
    let mut old = SignedLink::new(KEY, 1);
    old.set_time(now - 2 * NEW_STREAM_SLACK);
    let mut ep = Endpoint::new(1, 1);
    assert!(receive(&mut rx, &signed(&mut old, &mut ep, &disarm())).0.is_empty());
    // Half a minute behind is a new stream within the slack.
    let mut late = SignedLink::new(KEY, 2);
    late.set_time(now - NEW_STREAM_SLACK / 2);
    assert_eq!(receive(&mut rx, &signed(&mut late, &mut ep, &disarm())).0.len(), 1);
}

#[test]
fn a_stream_forgotten_when_the_table_is_full_cannot_be_replayed() {
    let mut rx = SignedLink::new(KEY, 0);
    let mut tx = SignedLink::new(KEY, 0);
    // One more sender than the table holds; the first is evicted by the last.
    let frames: Vec<Vec<u8>> =
        (0..=signing::STREAMS as u8).map(|sys| signed(&mut tx, &mut Endpoint::new(10 + sys, 1), &disarm())).collect();
    for f in &frames {
        assert_eq!(receive(&mut rx, f).0.len(), 1);
    }
    let (ok, bad, _) = receive(&mut rx, &frames[0]);
    assert!(ok.is_empty() && matches!(bad[..], [LinkError::BadSignature(_)]), "replayed after eviction: {bad:?}");
    // A fresh frame of that sender is admitted again.
    assert_eq!(receive(&mut rx, &signed(&mut tx, &mut Endpoint::new(10, 1), &disarm())).0.len(), 1);
}

#[test]
fn a_key_is_64_hexadecimal_digits() {
    let hex = "00ff".repeat(16);
    let key = parse_key(format!(" {hex}\n").as_bytes()).expect("a key");
    assert_eq!((key[0], key[1], key[31]), (0x00, 0xff, 0xff));
    assert_eq!(parse_key(b"00ff"), Err(KeyError::NotHex));
    assert_eq!(parse_key("zz".repeat(32).as_bytes()), Err(KeyError::NotHex));
    assert!(KeyError::NotHex.to_string().contains("64 hexadecimal digits"));
}

proptest::proptest! {
    /// Any single-byte change to a signed frame (the CRC made good again where it covers the
    /// byte) is refused or does not parse, and random bytes never panic a signed parser.
    #[test]
    fn a_changed_signed_frame_is_never_admitted(at in 0usize..400, flip in 1u8..=255, junk in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..600)) {
        let mut tx = SignedLink::new(KEY, 0);
        let good = signed(&mut tx, &mut Endpoint::new(255, 190), &disarm());
        let at = at % good.len();
        let mut bytes = good.clone();
        bytes[at] ^= flip;
        let n = bytes.len() - 13;
        if (1..n - 2).contains(&at) && at != 1 && at != 2 {
            use crossroom_firmware::mavlink::Message;
            let crc = crossroom_firmware::mavlink::calculate_crc(&bytes[1..n - 2], MavMessage::extra_crc(disarm().message_id()));
            bytes[n - 2..n].copy_from_slice(&crc.to_le_bytes());
        }
        let mut rx = SignedLink::new(KEY, 0);
        let (ok, _, _) = receive(&mut rx, &bytes);
        proptest::prop_assert!(ok.is_empty(), "byte {} changed and still admitted", at);
        let (_, _, p) = receive(&mut rx, &junk);
        proptest::prop_assert!(p.stats().frames == 0 || junk.len() >= 12);
    }
}

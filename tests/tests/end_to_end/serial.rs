//! The firmware's serial transport over a pseudo-terminal pair: MAVLink frames and a whole
//! camera frame cross a byte stream in both directions.

use std::time::{Duration, Instant};

use crossroom_firmware::host::SerialLink;
use crossroom_firmware::link::Link;
use crossroom_firmware::link::camera::{self, FrameAssembler};
use crossroom_firmware::link::frame::{Endpoint, FrameParser, MAX_FRAME};
use crossroom_firmware::link::messages::{self, BodyVelocity};
use crossroom_firmware::mavlink::dialects::common::MavMessage;
use serialport::TTYPort;

#[test]
fn mavlink_and_camera_frames_cross_a_serial_line() {
    let (a, b) = TTYPort::pair().expect("pseudo-terminal pair");
    let mut autopilot = SerialLink::from_port(Box::new(a));
    let mut firmware = SerialLink::from_port(Box::new(b));

    // Autopilot → firmware: a camera frame, as the SITL camera sends it.
    let (w, h) = (32u16, 24u16);
    let rgb: Vec<u8> = (0..w as usize * h as usize * 3).map(|i| (i % 253) as u8).collect();
    let hs = camera::handshake(w, h);
    let mut cam = Endpoint::new(1, messages::CAMERA_COMPONENT);
    let mut buf = [0u8; MAX_FRAME];
    let mut stream = Vec::new();
    let n = cam.encode(&MavMessage::DATA_TRANSMISSION_HANDSHAKE(hs.clone()), &mut buf).expect("encode");
    stream.extend_from_slice(&buf[..n]);
    for i in 0..hs.packets {
        let n = cam.encode(&MavMessage::ENCAPSULATED_DATA(camera::chunk(&rgb, i)), &mut buf).expect("encode");
        stream.extend_from_slice(&buf[..n]);
    }
    let writer = std::thread::spawn(move || {
        for c in stream.chunks(512) {
            autopilot.send(c).expect("write to pty");
        }
        autopilot
    });
    let mut parser = FrameParser::new();
    let mut asm: FrameAssembler<{ 32 * 24 * 3 }> = FrameAssembler::new();
    let mut got = None;
    let mut rx = [0u8; 4096];
    let t0 = Instant::now();
    while got.is_none() && t0.elapsed() < Duration::from_secs(10) {
        let n = firmware.recv(&mut rx).expect("read pty");
        let mut msgs = Vec::new();
        parser.feed(&rx[..n], |r| msgs.extend(r.ok().map(|(_, m)| m)));
        for m in msgs {
            match m {
                MavMessage::DATA_TRANSMISSION_HANDSHAKE(hs) => asm.on_handshake(&hs).expect("handshake"),
                MavMessage::ENCAPSULATED_DATA(c) => {
                    if let Some(f) = asm.on_chunk(&c).expect("in order") {
                        got = Some(f.rgb.to_vec());
                    }
                }
                _ => {}
            }
        }
    }
    let mut autopilot = writer.join().expect("writer");
    assert_eq!(got.as_deref(), Some(&rgb[..]), "camera frame over serial");

    // Firmware → autopilot: a setpoint.
    let mut fw = Endpoint::new(1, messages::FIRMWARE_COMPONENT);
    let sp = messages::setpoint(1234, BodyVelocity { forward: 0.4, right: 0.0, down: -0.1, yaw_rate: 0.2 });
    let n = fw.encode(&sp, &mut buf).expect("encode");
    firmware.send(&buf[..n]).expect("write");
    let mut parser = FrameParser::new();
    let mut seen = None;
    let t0 = Instant::now();
    while seen.is_none() && t0.elapsed() < Duration::from_secs(5) {
        let n = autopilot.recv(&mut rx).expect("read");
        parser.feed(&rx[..n], |r| seen = seen.take().or(r.ok().map(|(_, m)| m)));
    }
    assert_eq!(seen, Some(sp));
}

//! The firmware's main loop body, transport- and clock-agnostic: bytes in → MAVLink →
//! pilot and camera-frame assembly → policy → setpoints out. `crossroom-fw` calls
//! [`Runner::poll`] in a loop; tests drive it with a [`crate::link::MemoryLink`] and a fake
//! [`Clock`]; with an onboard camera it calls [`Runner::poll_camera`].

use crate::camera::{Camera, CameraError};
use crate::link::camera::{CameraFrame, FrameAssembler};
use crate::link::frame::{Endpoint, FrameParser, FrameSigning, LinkStats, MAX_FRAME, Unsigned};
use crate::link::messages::{CAMERA_COMPONENT, FIRMWARE_COMPONENT};
use crate::link::{Clock, IoError, Link};
use crate::pilot::{Pilot, PilotConfig};

/// Bytes read from the link per poll.
pub const RX_CHUNK: usize = 2048;
/// The policy as the runner calls it: a camera frame in, the 6-d control out.
type FramePolicyFn<'p> = dyn FnMut(&CameraFrame<'_>) -> [f32; 6] + 'p;

/// Most link reads before an onboard camera's frame is taken.
pub const MAX_DRAIN: usize = 64;

/// Parser, assembler, pilot and encoder, with fixed buffers; `CAP` bytes of camera frame;
/// the link's MAVLink 2 signing policy `S` (none by default).
pub struct Runner<const CAP: usize, S: FrameSigning = Unsigned> {
    parser: FrameParser,
    signing: S,
    assembler: FrameAssembler<CAP>,
    pilot: Pilot,
    me: Endpoint,
    rx: [u8; RX_CHUNK],
    tx: [u8; MAX_FRAME],
}

impl<const CAP: usize> Runner<CAP> {
    /// A runner for system `system_id` (component 191, onboard computer), the vehicle's:
    /// its autopilot is that system's component 1 and its camera component 100; messages of
    /// other systems are ignored.
    pub fn new(system_id: u8, cfg: PilotConfig) -> Self {
        Runner::with_signing(system_id, cfg, Unsigned)
    }
}

impl<const CAP: usize, S: FrameSigning> Runner<CAP, S> {
    /// [`Runner::new`] on a link with the signing policy `signing`: frames it does not admit
    /// are dropped (and counted in [`LinkStats::bad_signature`]), what the runner sends is
    /// encoded by it.
    pub fn with_signing(system_id: u8, cfg: PilotConfig, signing: S) -> Self {
        Runner {
            parser: FrameParser::new(),
            signing,
            assembler: FrameAssembler::new(),
            pilot: Pilot::new(PilotConfig { autopilot_system: system_id, ..cfg }),
            me: Endpoint::new(system_id, FIRMWARE_COMPONENT),
            rx: [0; RX_CHUNK],
            tx: [0; MAX_FRAME],
        }
    }

    /// The pilot.
    pub fn pilot(&self) -> &Pilot {
        &self.pilot
    }

    /// Link statistics.
    pub fn link_stats(&self) -> LinkStats {
        self.parser.stats()
    }

    /// Camera drop counters.
    pub fn camera_counts(&self) -> crate::link::camera::DropCounts {
        self.assembler.counts()
    }

    /// Receive what is waiting, run `policy` on each completed frame the pilot wants
    /// controlled, tick the pilot, and send what it queued.
    pub fn poll(
        &mut self,
        link: &mut dyn Link,
        clock: &dyn Clock,
        mut policy: impl FnMut(&CameraFrame<'_>) -> [f32; 6],
    ) -> Result<(), IoError> {
        self.receive(link, clock, Some(&mut policy))?;
        self.flush(link, clock)
    }

    /// [`Runner::poll`] with frames from an onboard `camera` instead of MAVLink (camera
    /// frames on the link are then ignored): receive what the link holds, take the
    /// camera's next frame, first read what the autopilot sent before it (its telemetry
    /// stamps the answer), run `policy` on it, tick, send. Returns the camera's error, if
    /// it gave one, for the caller to report; the pilot's frame-loss failsafe acts on the
    /// frames that did not come.
    pub fn poll_camera(
        &mut self,
        link: &mut dyn Link,
        clock: &dyn Clock,
        camera: &mut dyn Camera,
        mut policy: impl FnMut(&CameraFrame<'_>) -> [f32; 6],
    ) -> Result<Option<CameraError>, IoError> {
        self.drain(link, clock)?;
        let error = match camera.next_frame() {
            Ok(Some(frame)) => {
                self.drain(link, clock)?;
                fly_frame(&mut self.pilot, clock.now_ms(), &frame, &mut policy);
                None
            }
            Ok(None) => None,
            Err(e) => Some(e),
        };
        self.flush(link, clock)?;
        Ok(error)
    }

    /// Receive until the link is empty (at most [`MAX_DRAIN`] reads, so that a flood
    /// cannot starve the camera).
    fn drain(&mut self, link: &mut dyn Link, clock: &dyn Clock) -> Result<(), IoError> {
        for _ in 0..MAX_DRAIN {
            if self.receive(link, clock, None)? == 0 {
                break;
            }
        }
        Ok(())
    }

    /// Read one chunk from the link and handle its messages; camera frames over MAVLink
    /// are flown only when `policy` is given. The number of bytes read.
    fn receive(
        &mut self,
        link: &mut dyn Link,
        clock: &dyn Clock,
        mut policy: Option<&mut FramePolicyFn<'_>>,
    ) -> Result<usize, IoError> {
        let n = link.recv(&mut self.rx)?;
        let now = clock.now_ms();
        let system = u32::from(self.me.system_id);
        let (parser, assembler, pilot) = (&mut self.parser, &mut self.assembler, &mut self.pilot);
        parser.feed_with(&self.rx[..n], &mut self.signing, |r| {
            let Ok((h, m)) = r else { return };
            use mavlink::dialects::common::MavMessage as M;
            // The camera is this vehicle's (its component 100); frames from anyone else are
            // not flown on.
            let camera = h.system_id == system && h.component_id == CAMERA_COMPONENT;
            match (&m, policy.as_mut()) {
                (M::DATA_TRANSMISSION_HANDSHAKE(hs), Some(_)) if camera => {
                    let _ = assembler.on_handshake(hs);
                }
                (M::ENCAPSULATED_DATA(chunk), Some(policy)) if camera => {
                    if let Ok(Some(frame)) = assembler.on_chunk(chunk) {
                        fly_frame(pilot, now, &frame, *policy);
                    }
                }
                // An onboard camera flies: the link's camera frames are not this vehicle's eyes.
                (M::DATA_TRANSMISSION_HANDSHAKE(_) | M::ENCAPSULATED_DATA(_), None) if camera => {}
                (other, _) => pilot.on_message(now, h.system_id, h.component_id, other),
            }
        });
        Ok(n)
    }

    /// Tick the pilot and send what it queued.
    fn flush(&mut self, link: &mut dyn Link, clock: &dyn Clock) -> Result<(), IoError> {
        self.pilot.tick(clock.now_ms());
        for m in self.pilot.drain() {
            if let Ok(k) = self.me.encode_with(&mut self.signing, &m, &mut self.tx) {
                link.send(&self.tx[..k])?;
            }
        }
        Ok(())
    }
}

/// A completed frame: the pilot learns of it, and answers it with `policy` if it is crossing.
fn fly_frame(
    pilot: &mut Pilot,
    now: u64,
    frame: &CameraFrame<'_>,
    policy: &mut dyn FnMut(&CameraFrame<'_>) -> [f32; 6],
) {
    pilot.on_frame(now);
    if pilot.wants_control() {
        let c = policy(frame);
        pilot.on_control(now, &c);
    }
}

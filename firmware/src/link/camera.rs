//! Camera frames over MAVLink: DATA_TRANSMISSION_HANDSHAKE, then ENCAPSULATED_DATA chunks
//! with seqnr counting from 0, reassembled into a fixed-capacity buffer.
//!
//! Pixel format (set by the SITL camera, component 100): handshake `type` = RAW8U (2),
//! interleaved 8-bit RGB, row-major, top row first, so `size = 3 · width · height`;
//! `payload` = 253 bytes per chunk, `packets = ceil(size / payload)`.

use core::fmt;

use mavlink::dialects::common::{DATA_TRANSMISSION_HANDSHAKE_DATA, ENCAPSULATED_DATA_DATA, MavlinkDataStreamType};

/// Bytes of image data one ENCAPSULATED_DATA carries.
pub const CHUNK: usize = 253;
/// Bytes per pixel of the RGB format.
pub const CHANNELS: usize = 3;

/// Why a camera frame was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropReason {
    /// A new handshake arrived before the previous frame was complete.
    Incomplete,
    /// A chunk was skipped (lost or reordered).
    OutOfOrder,
    /// A chunk arrived twice.
    Duplicate,
    /// The announced frame does not fit the buffer.
    TooLarge,
    /// The handshake is inconsistent (packet count, payload size, pixel format).
    BadHandshake,
    /// A chunk arrived with no frame announced.
    NoHandshake,
}

impl fmt::Display for DropReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            DropReason::Incomplete => "camera frame incomplete",
            DropReason::OutOfOrder => "camera chunk out of order",
            DropReason::Duplicate => "camera chunk duplicated",
            DropReason::TooLarge => "camera frame too large",
            DropReason::BadHandshake => "inconsistent camera handshake",
            DropReason::NoHandshake => "camera chunk without handshake",
        })
    }
}

impl core::error::Error for DropReason {}

/// How many frames were dropped, and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DropCounts {
    /// Frames completed.
    pub completed: u32,
    /// See [`DropReason::Incomplete`].
    pub incomplete: u32,
    /// See [`DropReason::OutOfOrder`].
    pub out_of_order: u32,
    /// See [`DropReason::Duplicate`].
    pub duplicate: u32,
    /// See [`DropReason::TooLarge`].
    pub too_large: u32,
    /// See [`DropReason::BadHandshake`].
    pub bad_handshake: u32,
    /// See [`DropReason::NoHandshake`] (counted per chunk).
    pub no_handshake: u32,
}

impl DropCounts {
    /// All dropped frames.
    pub fn dropped(&self) -> u32 {
        self.incomplete + self.out_of_order + self.duplicate + self.too_large + self.bad_handshake
    }
}

/// A complete camera frame, borrowed from the assembler's buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraFrame<'a> {
    /// Width in pixels.
    pub width: u16,
    /// Height in pixels.
    pub height: u16,
    /// `3 · width · height` RGB bytes.
    pub rgb: &'a [u8],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Idle,
    /// Receiving: next expected seqnr.
    Receiving(u16),
    /// Ignoring chunks of a dropped frame until the next handshake.
    Discarding,
}

/// Reassembles camera frames into a buffer of `CAP` bytes.
pub struct FrameAssembler<const CAP: usize> {
    buf: [u8; CAP],
    size: usize,
    width: u16,
    height: u16,
    packets: u16,
    state: State,
    counts: DropCounts,
}

impl<const CAP: usize> Default for FrameAssembler<CAP> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const CAP: usize> FrameAssembler<CAP> {
    /// An idle assembler.
    pub const fn new() -> Self {
        FrameAssembler {
            buf: [0; CAP],
            size: 0,
            width: 0,
            height: 0,
            packets: 0,
            state: State::Idle,
            counts: DropCounts {
                completed: 0,
                incomplete: 0,
                out_of_order: 0,
                duplicate: 0,
                too_large: 0,
                bad_handshake: 0,
                no_handshake: 0,
            },
        }
    }

    /// Drop counters.
    pub fn counts(&self) -> DropCounts {
        self.counts
    }

    fn drop_frame(&mut self, why: DropReason) -> DropReason {
        let c = match why {
            DropReason::Incomplete => &mut self.counts.incomplete,
            DropReason::OutOfOrder => &mut self.counts.out_of_order,
            DropReason::Duplicate => &mut self.counts.duplicate,
            DropReason::TooLarge => &mut self.counts.too_large,
            DropReason::BadHandshake => &mut self.counts.bad_handshake,
            DropReason::NoHandshake => &mut self.counts.no_handshake,
        };
        *c = c.saturating_add(1);
        self.state = if why == DropReason::NoHandshake { self.state } else { State::Discarding };
        why
    }

    /// A handshake announces a new frame. Returns the reason if the previous frame was
    /// dropped as incomplete or the new one is refused.
    pub fn on_handshake(&mut self, hs: &DATA_TRANSMISSION_HANDSHAKE_DATA) -> Result<(), DropReason> {
        let prev = if matches!(self.state, State::Receiving(_)) {
            Err(self.drop_frame(DropReason::Incomplete))
        } else {
            Ok(())
        };
        let size = hs.size as usize;
        // Checked: on a 32-bit target 65535 × 65535 × 3 does not fit a usize.
        let px = (hs.width as usize).checked_mul(hs.height as usize).and_then(|p| p.checked_mul(CHANNELS));
        let packets_ok = hs.payload as usize == CHUNK && hs.packets as usize == size.div_ceil(CHUNK);
        if hs.mavtype != MavlinkDataStreamType::MAVLINK_DATA_STREAM_IMG_RAW8U
            || size == 0
            || px != Some(size)
            || !packets_ok
        {
            return Err(self.drop_frame(DropReason::BadHandshake));
        }
        if size > CAP {
            return Err(self.drop_frame(DropReason::TooLarge));
        }
        self.size = size;
        self.width = hs.width;
        self.height = hs.height;
        self.packets = hs.packets;
        self.state = State::Receiving(0);
        prev
    }

    /// A chunk arrived. Returns the frame when this chunk completes it.
    pub fn on_chunk(&mut self, chunk: &ENCAPSULATED_DATA_DATA) -> Result<Option<CameraFrame<'_>>, DropReason> {
        let next = match self.state {
            State::Receiving(n) => n,
            State::Discarding => return Ok(None),
            State::Idle => return Err(self.drop_frame(DropReason::NoHandshake)),
        };
        if chunk.seqnr < next {
            return Err(self.drop_frame(DropReason::Duplicate));
        }
        if chunk.seqnr > next {
            return Err(self.drop_frame(DropReason::OutOfOrder));
        }
        let off = next as usize * CHUNK;
        let n = CHUNK.min(self.size - off);
        self.buf[off..off + n].copy_from_slice(&chunk.data[..n]);
        if next + 1 == self.packets {
            self.state = State::Idle;
            self.counts.completed = self.counts.completed.saturating_add(1);
            return Ok(Some(CameraFrame { width: self.width, height: self.height, rgb: &self.buf[..self.size] }));
        }
        self.state = State::Receiving(next + 1);
        Ok(None)
    }
}

/// The handshake announcing an RGB frame of `width × height`.
pub fn handshake(width: u16, height: u16) -> DATA_TRANSMISSION_HANDSHAKE_DATA {
    let size = width as u32 * height as u32 * CHANNELS as u32;
    DATA_TRANSMISSION_HANDSHAKE_DATA {
        size,
        width,
        height,
        packets: (size as usize).div_ceil(CHUNK) as u16,
        mavtype: MavlinkDataStreamType::MAVLINK_DATA_STREAM_IMG_RAW8U,
        payload: CHUNK as u8,
        jpg_quality: 0,
    }
}

/// Chunk `i` of `rgb`, zero-padded.
pub fn chunk(rgb: &[u8], i: u16) -> ENCAPSULATED_DATA_DATA {
    let mut data = [0u8; CHUNK];
    let off = i as usize * CHUNK;
    if off < rgb.len() {
        let n = CHUNK.min(rgb.len() - off);
        data[..n].copy_from_slice(&rgb[off..off + n]);
    }
    ENCAPSULATED_DATA_DATA { seqnr: i, data }
}

//! The firmware's MAVLink link: framing ([`frame`]), camera-frame reassembly ([`camera`]),
//! the messages it sends ([`messages`]), MAVLink 2 message signing ([`signing`]) and the
//! transport trait ([`Link`]).

pub mod camera;
pub mod frame;
pub mod messages;
pub mod signing;

use core::fmt;

/// Transport errors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IoError {
    /// The peer or device is gone.
    Disconnected,
    /// The datagram or write did not fit.
    Overflow,
    /// Any other transport failure.
    Other,
}

impl fmt::Display for IoError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            IoError::Disconnected => "link disconnected",
            IoError::Overflow => "link buffer overflow",
            IoError::Other => "link I/O error",
        })
    }
}

impl core::error::Error for IoError {}

/// A byte transport to the autopilot: a UDP socket, a serial line, or an in-memory fake.
pub trait Link {
    /// Send bytes (one or more whole MAVLink frames).
    fn send(&mut self, bytes: &[u8]) -> Result<(), IoError>;
    /// Receive available bytes into `buf` without blocking longer than the transport's
    /// poll interval; `Ok(0)` when nothing arrived.
    fn recv(&mut self, buf: &mut [u8]) -> Result<usize, IoError>;
}

/// A monotonic millisecond clock.
pub trait Clock {
    /// Milliseconds since an arbitrary start.
    fn now_ms(&self) -> u64;
}

/// In-memory link for host tests: what the firmware sends is collected in `sent`; bytes
/// queued in `incoming` are delivered by `recv`.
pub struct MemoryLink<const N: usize> {
    /// Bytes sent by the firmware.
    pub sent: heapless::Vec<u8, N>,
    /// Bytes waiting to be received.
    pub incoming: heapless::Deque<u8, N>,
}

impl<const N: usize> Default for MemoryLink<N> {
    fn default() -> Self {
        MemoryLink { sent: heapless::Vec::new(), incoming: heapless::Deque::new() }
    }
}

impl<const N: usize> Link for MemoryLink<N> {
    fn send(&mut self, bytes: &[u8]) -> Result<(), IoError> {
        self.sent.extend_from_slice(bytes).map_err(|_| IoError::Overflow)
    }
    fn recv(&mut self, buf: &mut [u8]) -> Result<usize, IoError> {
        let mut n = 0;
        while n < buf.len() {
            match self.incoming.pop_front() {
                Some(b) => {
                    buf[n] = b;
                    n += 1;
                }
                None => break,
            }
        }
        Ok(n)
    }
}

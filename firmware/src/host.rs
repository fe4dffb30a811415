//! Companion-computer side (feature `std`): UDP and serial transports and a wall clock.

use std::io::{ErrorKind, Read, Write};
use std::net::{ToSocketAddrs, UdpSocket};
use std::time::{Duration, Instant};

use crate::link::{Clock, IoError, Link};

/// Errors opening a transport.
#[derive(Debug)]
pub enum OpenError {
    /// The `--link` spec does not parse.
    BadSpec(String),
    /// The OS refused.
    Io(String, std::io::Error),
    /// The serial port could not be opened.
    Serial(String, serialport::Error),
}

impl std::fmt::Display for OpenError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            OpenError::BadSpec(s) => {
                write!(f, "bad link `{s}`: expected udp:HOST:PORT or serial:DEVICE:BAUD (e.g. udp:127.0.0.1:14540)")
            }
            OpenError::Io(s, e) => write!(f, "cannot open link `{s}`: {e}"),
            OpenError::Serial(s, e) => write!(f, "cannot open serial link `{s}`: {e}"),
        }
    }
}

impl std::error::Error for OpenError {}

/// UDP to the autopilot: sends to `HOST:PORT` from an ephemeral port and receives replies.
pub struct UdpLink {
    socket: UdpSocket,
}

impl UdpLink {
    /// Connect to `addr` (e.g. `127.0.0.1:14540`); `recv` waits at most `poll`, and not at
    /// all with a zero `poll` (the loop then waits on something else: an onboard camera).
    pub fn connect(addr: &str, poll: Duration) -> Result<Self, OpenError> {
        let target = addr
            .to_socket_addrs()
            .map_err(|e| OpenError::Io(addr.into(), e))?
            .next()
            .ok_or_else(|| OpenError::BadSpec(addr.into()))?;
        let bind = if target.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" };
        let socket = UdpSocket::bind(bind).map_err(|e| OpenError::Io(addr.into(), e))?;
        socket.connect(target).map_err(|e| OpenError::Io(addr.into(), e))?;
        if poll.is_zero() {
            // Non-blocking: a read timeout rounds up to a kernel tick (4–10 ms).
            socket.set_nonblocking(true)
        } else {
            socket.set_read_timeout(Some(poll.max(Duration::from_micros(100))))
        }
        .map_err(|e| OpenError::Io(addr.into(), e))?;
        Ok(UdpLink { socket })
    }
}

impl Link for UdpLink {
    fn send(&mut self, bytes: &[u8]) -> Result<(), IoError> {
        match self.socket.send(bytes) {
            Ok(_) => Ok(()),
            // Nothing listens yet (ICMP port unreachable): the autopilot may start later.
            Err(e) if e.kind() == ErrorKind::ConnectionRefused => Ok(()),
            Err(_) => Err(IoError::Other),
        }
    }
    fn recv(&mut self, buf: &mut [u8]) -> Result<usize, IoError> {
        match self.socket.recv(buf) {
            Ok(n) => Ok(n),
            Err(e)
                if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::ConnectionRefused) =>
            {
                Ok(0)
            }
            Err(_) => Err(IoError::Other),
        }
    }
}

/// A serial line (e.g. a flight controller's TELEM port on a companion computer).
pub struct SerialLink {
    port: Box<dyn serialport::SerialPort>,
}

impl SerialLink {
    /// Open `device` at `baud`; reads wait at most `poll` (zero: not at all).
    pub fn open(device: &str, baud: u32, poll: Duration) -> Result<Self, OpenError> {
        let port = serialport::new(device, baud)
            .timeout(poll)
            .open()
            .map_err(|e| OpenError::Serial(format!("{device}:{baud}"), e))?;
        Ok(SerialLink { port })
    }

    /// Wrap an already open port (e.g. one end of a pseudo-terminal pair in tests).
    pub fn from_port(port: Box<dyn serialport::SerialPort>) -> Self {
        SerialLink { port }
    }
}

impl Link for SerialLink {
    fn send(&mut self, bytes: &[u8]) -> Result<(), IoError> {
        self.port.write_all(bytes).map_err(|_| IoError::Other)
    }
    fn recv(&mut self, buf: &mut [u8]) -> Result<usize, IoError> {
        match self.port.read(buf) {
            Ok(n) => Ok(n),
            Err(e) if matches!(e.kind(), ErrorKind::TimedOut | ErrorKind::WouldBlock) => Ok(0),
            Err(e) if e.kind() == ErrorKind::BrokenPipe => Err(IoError::Disconnected),
            Err(_) => Err(IoError::Other),
        }
    }
}

/// Open `udp:HOST:PORT` or `serial:DEVICE:BAUD`; reads wait at most `poll` (zero: not at all).
pub fn open_link(spec: &str, poll: Duration) -> Result<Box<dyn Link + Send>, OpenError> {
    if let Some(addr) = spec.strip_prefix("udp:") {
        if addr.rsplit_once(':').is_none_or(|(h, p)| h.is_empty() || p.parse::<u16>().is_err()) {
            return Err(OpenError::BadSpec(spec.into()));
        }
        return Ok(Box::new(UdpLink::connect(addr, poll)?));
    }
    if let Some(rest) = spec.strip_prefix("serial:") {
        let (dev, baud) = rest.rsplit_once(':').ok_or_else(|| OpenError::BadSpec(spec.into()))?;
        let baud: u32 = baud.parse().map_err(|_| OpenError::BadSpec(spec.into()))?;
        if dev.is_empty() || baud == 0 {
            return Err(OpenError::BadSpec(spec.into()));
        }
        return Ok(Box::new(SerialLink::open(dev, baud, poll)?));
    }
    Err(OpenError::BadSpec(spec.into()))
}

/// Wall clock since creation.
pub struct StdClock(Instant);

impl Default for StdClock {
    fn default() -> Self {
        StdClock(Instant::now())
    }
}

impl Clock for StdClock {
    fn now_ms(&self) -> u64 {
        self.0.elapsed().as_millis() as u64
    }
}

/// Read an int8 policy blob, refusing files over [`MAX_BLOB_BYTES`] before reading them
/// whole (`--policy /dev/zero` must not exhaust memory). The tools' `crossroom_io::read_capped`
/// does the same for them; the firmware depends on no crate of ours, so it has its own.
///
/// [`MAX_BLOB_BYTES`]: crate::policy::blob::MAX_BLOB_BYTES
pub fn read_blob(path: &std::path::Path) -> std::io::Result<Vec<u8>> {
    let max = crate::policy::blob::MAX_BLOB_BYTES;
    let mut out = Vec::new();
    std::fs::File::open(path)?.take(max + 1).read_to_end(&mut out)?;
    if out.len() as u64 > max {
        return Err(std::io::Error::other(format!("larger than {max} bytes: not a policy blob")));
    }
    Ok(out)
}

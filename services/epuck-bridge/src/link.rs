//! The two links to a robot, each doing one exchange per frame: send the wheel speeds and the
//! sensor request, wait (bounded) for the answer.

use crate::protocol::{self, Decoder, Packet, Reading};
use nix::fcntl::OFlag;
use nix::poll::{poll, PollFd, PollFlags, PollTimeout};
use nix::sys::termios::{self, BaudRate, FlushArg, SetArg};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::os::fd::AsFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Where the robot is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkSpec {
    /// Wi-Fi: `host:port` of the e-puck2's TCP server (port 1000 on the robot).
    Wifi(String),
    /// A serial port or Bluetooth RFCOMM device, and its baud rate.
    Serial(PathBuf, u32),
}

impl std::fmt::Display for LinkSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LinkSpec::Wifi(a) => write!(f, "wifi:{a}"),
            LinkSpec::Serial(p, b) => write!(f, "serial:{}@{b}", p.display()),
        }
    }
}

/// Why an exchange gave no reading.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// No (complete) answer within the timeout.
    #[error("no answer within {0:?}")]
    Timeout(Duration),
    /// The robot closed the link.
    #[error("the link was closed")]
    Closed,
    /// The answer could not be a real one (sercom: a value above 4095, or a short answer).
    #[error("malformed answer: {0}")]
    Malformed(String),
    /// The operating system refused.
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// Counters of what a link skipped, for the bridge's report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Bytes that framed no packet (Wi-Fi) or answers with impossible values (sercom).
    pub garbled_bytes: u64,
    /// Misframed sensors packets skipped.
    pub implausible: u64,
    /// Answers that were cut short (sercom) or arrived after their frame (Wi-Fi: stale).
    pub short_or_stale: u64,
}

/// A connected robot.
pub trait Link: Send {
    /// Sends the speeds (steps/s) and waits up to `timeout` for the sensors.
    fn exchange(&mut self, left: i16, right: i16, timeout: Duration) -> Result<Reading, LinkError>;
    /// What it skipped so far.
    fn stats(&self) -> LinkStats;
}

/// Opens `spec`, giving up after `timeout`.
pub fn connect(spec: &LinkSpec, timeout: Duration) -> Result<Box<dyn Link>, LinkError> {
    Ok(match spec {
        LinkSpec::Wifi(addr) => Box::new(Wifi::connect(addr, timeout)?),
        LinkSpec::Serial(path, baud) => Box::new(Serial::open(path, *baud)?),
    })
}

/// The Wi-Fi link: a TCP stream and the packet decoder.
pub struct Wifi {
    stream: TcpStream,
    decoder: Decoder,
    stale: u64,
}

impl Wifi {
    fn connect(addr: &str, timeout: Duration) -> Result<Wifi, LinkError> {
        let addrs: Vec<SocketAddr> = addr
            .to_socket_addrs()
            .map_err(|e| std::io::Error::new(e.kind(), format!("{addr}: {e}")))?
            .collect();
        let mut last = None;
        for a in addrs {
            match TcpStream::connect_timeout(&a, timeout) {
                Ok(stream) => {
                    stream.set_nodelay(true)?;
                    return Ok(Wifi {
                        stream,
                        decoder: Decoder::new(),
                        stale: 0,
                    });
                }
                Err(e) => last = Some(e),
            }
        }
        Err(LinkError::Io(last.unwrap_or_else(|| {
            std::io::Error::new(std::io::ErrorKind::NotFound, format!("{addr}: no address"))
        })))
    }

    /// Discards what arrived since the last exchange (answers that came too late).
    fn drain_stale(&mut self) -> Result<(), LinkError> {
        self.stream.set_nonblocking(true)?;
        let mut buf = [0u8; 4096];
        let result = loop {
            match self.stream.read(&mut buf) {
                Ok(0) => break Err(LinkError::Closed),
                Ok(n) => self.decoder.push(&buf[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break Ok(()),
                Err(e) => break Err(LinkError::Io(e)),
            }
        };
        self.stream.set_nonblocking(false)?;
        while let Some(p) = self.decoder.next_packet() {
            if matches!(p, Packet::Sensors(_)) {
                self.stale += 1;
            }
        }
        result
    }
}

impl Link for Wifi {
    fn exchange(&mut self, left: i16, right: i16, timeout: Duration) -> Result<Reading, LinkError> {
        self.drain_stale()?;
        self.stream
            .write_all(&protocol::wifi_command(left, right))?;
        let deadline = Instant::now() + timeout;
        let mut buf = [0u8; 4096];
        loop {
            while let Some(p) = self.decoder.next_packet() {
                if let Packet::Sensors(r) = p {
                    return Ok(r);
                }
            }
            let left_time = deadline.saturating_duration_since(Instant::now());
            if left_time.is_zero() {
                return Err(LinkError::Timeout(timeout));
            }
            self.stream.set_read_timeout(Some(left_time))?;
            match self.stream.read(&mut buf) {
                Ok(0) => return Err(LinkError::Closed),
                Ok(n) => self.decoder.push(&buf[..n]),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    return Err(LinkError::Timeout(timeout))
                }
                Err(e) => return Err(LinkError::Io(e)),
            }
        }
    }

    fn stats(&self) -> LinkStats {
        LinkStats {
            garbled_bytes: self.decoder.stats.garbled_bytes,
            implausible: self.decoder.stats.implausible,
            short_or_stale: self.stale,
        }
    }
}

/// The serial (or RFCOMM) link: a raw-mode tty.
pub struct Serial {
    file: std::fs::File,
    stats: LinkStats,
}

fn baud_constant(baud: u32) -> Option<BaudRate> {
    Some(match baud {
        9600 => BaudRate::B9600,
        19200 => BaudRate::B19200,
        38400 => BaudRate::B38400,
        57600 => BaudRate::B57600,
        115200 => BaudRate::B115200,
        230400 => BaudRate::B230400,
        460800 => BaudRate::B460800,
        921600 => BaudRate::B921600,
        _ => return None,
    })
}

impl Serial {
    fn open(path: &Path, baud: u32) -> Result<Serial, LinkError> {
        let speed = baud_constant(baud).ok_or_else(|| {
            LinkError::Io(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("baud {baud}: expected 9600, 19200, 38400, 57600, 115200, 230400, 460800 or 921600"),
            ))
        })?;
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(OFlag::O_NOCTTY.bits()) // a tty, but not our controlling terminal
            .open(path)
            .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display())))?;
        let tty = |e: nix::errno::Errno| {
            let e = std::io::Error::from(e);
            std::io::Error::new(e.kind(), format!("{}: {e}", path.display()))
        };
        let mut t = termios::tcgetattr(&file).map_err(tty)?;
        termios::cfmakeraw(&mut t);
        termios::cfsetspeed(&mut t, speed).map_err(tty)?;
        termios::tcsetattr(&file, SetArg::TCSANOW, &t).map_err(tty)?;
        termios::tcflush(&file, FlushArg::TCIOFLUSH).map_err(tty)?;
        Ok(Serial {
            file,
            stats: LinkStats::default(),
        })
    }

    /// Waits up to `timeout` for the descriptor to be readable.
    fn readable(&self, timeout: Duration) -> Result<bool, LinkError> {
        let ms = timeout.as_millis().min(i32::MAX as u128) as i32;
        let mut p = [PollFd::new(self.file.as_fd(), PollFlags::POLLIN)];
        let n = match poll(
            &mut p,
            PollTimeout::try_from(ms).unwrap_or(PollTimeout::MAX),
        ) {
            Ok(n) => n,
            Err(nix::errno::Errno::EINTR) => return Ok(false),
            Err(e) => return Err(std::io::Error::from(e).into()),
        };
        let revents = p[0].revents().unwrap_or(PollFlags::empty());
        if n > 0
            && revents.intersects(PollFlags::POLLHUP | PollFlags::POLLERR)
            && !revents.contains(PollFlags::POLLIN)
        {
            return Err(LinkError::Closed);
        }
        Ok(n > 0)
    }
}

impl Link for Serial {
    fn exchange(&mut self, left: i16, right: i16, timeout: Duration) -> Result<Reading, LinkError> {
        // Drop what a previous answer left unread (a failed flush only risks a stale reply,
        // which the length and range checks below catch).
        let _ = termios::tcflush(&self.file, FlushArg::TCIFLUSH);
        self.file
            .write_all(&protocol::sercom_request(left, right))?;
        let deadline = Instant::now() + timeout;
        let mut reply = [0u8; protocol::SERCOM_REPLY_LEN];
        let mut got = 0;
        while got < reply.len() {
            let left_time = deadline.saturating_duration_since(Instant::now());
            if left_time.is_zero() || !self.readable(left_time)? {
                if got > 0 {
                    self.stats.short_or_stale += 1;
                    return Err(LinkError::Malformed(format!(
                        "{got} of {} bytes before the timeout",
                        reply.len()
                    )));
                }
                return Err(LinkError::Timeout(timeout));
            }
            match self.file.read(&mut reply[got..]) {
                Ok(0) => return Err(LinkError::Closed),
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) if e.raw_os_error() == Some(nix::errno::Errno::EIO as i32) => {
                    return Err(LinkError::Closed)
                }
                Err(e) => return Err(e.into()),
            }
        }
        protocol::parse_sercom_reply(&reply).ok_or_else(|| {
            self.stats.garbled_bytes += reply.len() as u64;
            LinkError::Malformed("a proximity above 4095".into())
        })
    }

    fn stats(&self) -> LinkStats {
        self.stats
    }
}

//! The systemd notify protocol (`sd_notify`), without libsystemd.
//!
//! Under `Type=notify` (deploy/sbw.service, docs/systemd.md) systemd passes
//! the address of a datagram socket in `NOTIFY_SOCKET` and, with
//! `WatchdogSec=`, the watchdog timeout in `WATCHDOG_USEC`. This module owns
//! that socket and the few messages sbw sends on it:
//!
//! - `READY=1` ([`Notifier::ready`]) once the drives are enabled and the
//!   1 ms loop is ticking;
//! - `WATCHDOG=1` ([`Notifier::watchdog`]) every [`watchdog_interval`]
//!   (half of `WatchdogSec=`), and only while the loop is healthy: the
//!   caller pings only if the loop's tick counter advanced since the last
//!   ping, so a loop that stopped ticking stops the pings and systemd
//!   aborts the process after `WatchdogSec=`;
//! - `STOPPING=1` ([`Notifier::stopping`]) when the stop ramp begins;
//! - `STATUS=...` ([`Notifier::status`]), a one-line status for
//!   `systemctl status`.
//!
//! Called from the daemon's consumer thread (`sbw-log`, normal priority)
//! only, never from the real-time tick: each message is a system call, and
//! [`Notifier::status`] allocates.
//!
//! The socket is non-blocking. A message that cannot be queued at once
//! (systemd not reading, a full socket buffer) is an
//! [`std::io::ErrorKind::WouldBlock`] error for the caller to count; it is
//! never retried here, so notifying can never stall the consumer thread.
//! The address is given with every datagram (no `connect`), as
//! `sd_notify` does, so a re-executed systemd that re-created its socket
//! still receives the next message.

use core::time::Duration;
use std::ffi::OsStr;
use std::io;
use std::os::linux::net::SocketAddrExt;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::path::Path;

/// Longest `STATUS=` text sent, in bytes; longer text is cut at a character
/// boundary (systemd drops a whole message above its buffer size).
pub const MAX_STATUS_LEN: usize = 1024;

/// A handle on systemd's notification socket.
#[derive(Debug)]
pub struct Notifier {
    socket: UnixDatagram,
    addr: SocketAddr,
}

impl Notifier {
    /// The notifier systemd asks for through `NOTIFY_SOCKET`; `None` when
    /// the variable is unset or empty (not started by systemd, or not
    /// `Type=notify`), or when its value is unusable (use
    /// [`Notifier::from_socket_value`] for the reason).
    pub fn from_env() -> Option<Notifier> {
        let value = std::env::var_os("NOTIFY_SOCKET")?;
        if value.is_empty() {
            return None;
        }
        Notifier::from_socket_value(&value).ok()
    }

    /// A notifier for a `NOTIFY_SOCKET` value: an absolute filesystem path,
    /// or `@name` for the abstract socket `name`. Anything else (a relative
    /// path, a `vsock:` address, an empty value) is
    /// [`std::io::ErrorKind::InvalidInput`].
    pub fn from_socket_value(value: &OsStr) -> io::Result<Notifier> {
        let bytes = value.as_bytes();
        match bytes.first() {
            Some(b'@') => Notifier::to_abstract(&bytes[1..]),
            Some(b'/') => Notifier::to_path(value),
            _ => Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!(
                    "NOTIFY_SOCKET={}: expected an absolute path or @abstract-name",
                    value.to_string_lossy()
                ),
            )),
        }
    }

    /// A notifier sending to the datagram socket bound at `path`.
    pub fn to_path(path: impl AsRef<Path>) -> io::Result<Notifier> {
        Notifier::to_addr(SocketAddr::from_pathname(path)?)
    }

    /// A notifier sending to the abstract datagram socket `name` (without
    /// the leading `@` or NUL).
    pub fn to_abstract(name: &[u8]) -> io::Result<Notifier> {
        Notifier::to_addr(SocketAddr::from_abstract_name(name)?)
    }

    fn to_addr(addr: SocketAddr) -> io::Result<Notifier> {
        let socket = UnixDatagram::unbound()?;
        socket.set_nonblocking(true)?;
        Ok(Notifier { socket, addr })
    }

    /// `READY=1`: start-up is complete (drives enabled, loop ticking).
    pub fn ready(&self) -> io::Result<()> {
        self.send(b"READY=1")
    }

    /// `WATCHDOG=1`: the keep-alive ping; send only if the loop ticked
    /// since the previous one.
    pub fn watchdog(&self) -> io::Result<()> {
        self.send(b"WATCHDOG=1")
    }

    /// `STOPPING=1`: the stop (the torque ramp to zero) has begun.
    pub fn stopping(&self) -> io::Result<()> {
        self.send(b"STOPPING=1")
    }

    /// `STATUS=text`, shown by `systemctl status`. Line breaks and NULs in
    /// `text` become spaces (a line break would start another assignment),
    /// and the text is cut to [`MAX_STATUS_LEN`] bytes.
    pub fn status(&self, text: &str) -> io::Result<()> {
        let mut end = text.len().min(MAX_STATUS_LEN);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let mut msg = String::with_capacity("STATUS=".len() + end);
        msg.push_str("STATUS=");
        msg.extend(text[..end].chars().map(|c| match c {
            '\n' | '\r' | '\0' => ' ',
            c => c,
        }));
        self.send(msg.as_bytes())
    }

    /// One datagram, one attempt.
    fn send(&self, msg: &[u8]) -> io::Result<()> {
        let sent = self.socket.send_to_addr(msg, &self.addr)?;
        if sent == msg.len() {
            Ok(())
        } else {
            Err(io::Error::new(
                io::ErrorKind::WriteZero,
                format!("notify: sent {sent} of {} bytes", msg.len()),
            ))
        }
    }
}

/// How often to send `WATCHDOG=1`: half of the `WATCHDOG_USEC` systemd set
/// (its recommendation), or `None` when no watchdog is asked of this process
/// (unset or invalid `WATCHDOG_USEC`, or `WATCHDOG_PID` naming another
/// process).
pub fn watchdog_interval() -> Option<Duration> {
    let usec = std::env::var_os("WATCHDOG_USEC")?;
    let pid = std::env::var_os("WATCHDOG_PID");
    let pid = match &pid {
        Some(p) => Some(p.to_str()?),
        None => None,
    };
    watchdog_interval_from(usec.to_str()?, pid, std::process::id())
}

/// [`watchdog_interval`] over explicit values: `usec` is `WATCHDOG_USEC`
/// (a positive, finite number of microseconds), `pid` is `WATCHDOG_PID` if
/// set (it must equal `own_pid`). Returns half of the timeout.
pub fn watchdog_interval_from(usec: &str, pid: Option<&str>, own_pid: u32) -> Option<Duration> {
    let usec: u64 = usec.parse().ok()?;
    // 0 is "no watchdog"; u64::MAX is systemd's USEC_INFINITY
    if usec == 0 || usec == u64::MAX {
        return None;
    }
    if let Some(pid) = pid {
        if pid.parse::<u32>().ok()? != own_pid {
            return None;
        }
    }
    Some(Duration::from_micros(usec) / 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    /// A unique name per test (tests run in parallel, and in parallel runs).
    fn unique(tag: &str) -> String {
        use core::sync::atomic::{AtomicU32, Ordering};
        static N: AtomicU32 = AtomicU32::new(0);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        format!(
            "sbw-notify-{tag}-{}-{}-{nanos}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        )
    }

    /// A receiving socket bound to a fresh temp path, removed on drop.
    struct PathSocket {
        socket: UnixDatagram,
        dir: PathBuf,
    }

    impl PathSocket {
        fn new() -> PathSocket {
            let dir = std::env::temp_dir().join(unique("dir"));
            std::fs::create_dir(&dir).unwrap();
            let socket = UnixDatagram::bind(dir.join("notify")).unwrap();
            socket
                .set_read_timeout(Some(Duration::from_secs(5)))
                .unwrap();
            PathSocket { socket, dir }
        }
        fn path(&self) -> PathBuf {
            self.dir.join("notify")
        }
    }

    impl Drop for PathSocket {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }

    fn recv(socket: &UnixDatagram) -> Vec<u8> {
        let mut buf = vec![0u8; 4096];
        let n = socket.recv(&mut buf).unwrap();
        buf.truncate(n);
        buf
    }

    #[test]
    fn sends_the_exact_messages_to_a_path_socket() {
        let rx = PathSocket::new();
        let n = Notifier::to_path(rx.path()).unwrap();
        n.ready().unwrap();
        n.watchdog().unwrap();
        n.stopping().unwrap();
        n.status("active, 1000 ticks").unwrap();
        assert_eq!(recv(&rx.socket), b"READY=1");
        assert_eq!(recv(&rx.socket), b"WATCHDOG=1");
        assert_eq!(recv(&rx.socket), b"STOPPING=1");
        assert_eq!(recv(&rx.socket), b"STATUS=active, 1000 ticks");
    }

    #[test]
    fn notify_socket_value_with_a_path() {
        let rx = PathSocket::new();
        let n = Notifier::from_socket_value(rx.path().as_os_str()).unwrap();
        n.ready().unwrap();
        assert_eq!(recv(&rx.socket), b"READY=1");
    }

    #[test]
    fn sends_to_an_abstract_socket() {
        let name = unique("abstract");
        let rx = UnixDatagram::bind_addr(&SocketAddr::from_abstract_name(&name).unwrap()).unwrap();
        rx.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let n = Notifier::from_socket_value(OsStr::new(&format!("@{name}"))).unwrap();
        n.ready().unwrap();
        n.watchdog().unwrap();
        n.stopping().unwrap();
        n.status("fault: ramping to zero").unwrap();
        assert_eq!(recv(&rx), b"READY=1");
        assert_eq!(recv(&rx), b"WATCHDOG=1");
        assert_eq!(recv(&rx), b"STOPPING=1");
        assert_eq!(recv(&rx), b"STATUS=fault: ramping to zero");
        let n = Notifier::to_abstract(name.as_bytes()).unwrap();
        n.watchdog().unwrap();
        assert_eq!(recv(&rx), b"WATCHDOG=1");
    }

    #[test]
    fn status_cannot_inject_assignments_and_is_bounded() {
        let rx = PathSocket::new();
        let n = Notifier::to_path(rx.path()).unwrap();
        n.status("a\nSTOPPING=1\r\0b").unwrap();
        assert_eq!(recv(&rx.socket), b"STATUS=a STOPPING=1  b");
        // 'é' is two bytes: the cut lands mid-character and moves back
        let long = format!("x{}", "é".repeat(MAX_STATUS_LEN));
        n.status(&long).unwrap();
        let got = recv(&rx.socket);
        let text = core::str::from_utf8(&got[b"STATUS=".len()..]).unwrap();
        assert_eq!(text.len(), MAX_STATUS_LEN - 1);
        assert!(long.starts_with(text));
    }

    #[test]
    fn rejects_unusable_socket_values() {
        for v in ["", "relative/path", "vsock:2:1234", "notify"] {
            let e = Notifier::from_socket_value(OsStr::new(v)).unwrap_err();
            assert_eq!(e.kind(), io::ErrorKind::InvalidInput, "{v:?}");
        }
        // longer than sun_path
        let long = format!("/{}", "a".repeat(200));
        assert!(Notifier::from_socket_value(OsStr::new(&long)).is_err());
    }

    #[test]
    fn a_missing_listener_is_an_error_not_a_panic() {
        let dir = std::env::temp_dir().join(unique("gone"));
        let n = Notifier::to_path(dir.join("notify")).unwrap();
        assert!(n.ready().is_err());
    }

    #[test]
    fn a_full_socket_buffer_is_would_block_at_once() {
        // nobody reads: the receive queue fills, and the next send must
        // return WouldBlock instead of waiting
        let rx = PathSocket::new();
        let n = Notifier::to_path(rx.path()).unwrap();
        let mut sent = 0u32;
        let err = loop {
            match n.watchdog() {
                Ok(()) => sent += 1,
                Err(e) => break e,
            }
            assert!(sent < 1_000_000, "the queue never filled");
        };
        assert_eq!(err.kind(), io::ErrorKind::WouldBlock);
        assert!(sent > 0);
        // still WouldBlock, still immediate
        assert_eq!(n.watchdog().unwrap_err().kind(), io::ErrorKind::WouldBlock);
        // draining one makes room for one
        assert_eq!(recv(&rx.socket), b"WATCHDOG=1");
        n.watchdog().unwrap();
    }

    #[test]
    fn watchdog_interval_parsing() {
        let me = 4242;
        // garbage, empty, zero, negative, infinity
        for usec in ["", "abc", "2s", "0", "-5", "1.5", "18446744073709551615"] {
            assert_eq!(watchdog_interval_from(usec, None, me), None, "{usec:?}");
        }
        // another process's watchdog, or an unreadable pid
        assert_eq!(watchdog_interval_from("2000000", Some("1"), me), None);
        assert_eq!(watchdog_interval_from("2000000", Some("x"), me), None);
        assert_eq!(watchdog_interval_from("2000000", Some(""), me), None);
        // valid: half the timeout
        assert_eq!(
            watchdog_interval_from("2000000", Some("4242"), me),
            Some(Duration::from_secs(1))
        );
        assert_eq!(
            watchdog_interval_from("2000000", None, me),
            Some(Duration::from_secs(1))
        );
        assert_eq!(
            watchdog_interval_from("3", None, me),
            Some(Duration::from_nanos(1500))
        );
    }
}

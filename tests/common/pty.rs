//! A terminal for the live-view tests, with nothing installed: a pseudo-terminal of the test's
//! own (`openpty`), the command's output fed through a VT100 emulator (the `vt100` crate) and
//! its screen read back as text, as a person would see it.

use std::fs::File;
use std::io::Read;
use std::os::fd::{FromRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use obsloop::runtime::poll::poll_for;

/// 120×60: tall enough that a run's summary with a list of faults still shows its first line.
const ROWS: u16 = 60;
const COLS: u16 = 120;

/// `sh -c COMMAND` in a terminal of its own (its own session, the pty as its controlling
/// terminal); the whole session is hung up and reaped on drop.
pub struct Pty {
    child: Child,
    screen: Arc<Mutex<vt100::Parser>>,
    reader: Option<JoinHandle<()>>,
}

impl Pty {
    pub fn start(command: &str) -> Self {
        let (master, slave) = open_pty();
        let mut cmd = Command::new("sh");
        cmd.args(["-c", command])
            .env("TERM", "xterm-256color")
            .stdin(Stdio::from(slave.try_clone().expect("dup the pty")))
            .stdout(Stdio::from(slave.try_clone().expect("dup the pty")))
            .stderr(Stdio::from(slave));
        // SAFETY: only async-signal-safe calls between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                if libc::setsid() < 0 || libc::ioctl(0, libc::TIOCSCTTY, 0) < 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = cmd.spawn().expect("start sh in the pty");
        drop(cmd); // the parent's copies of the slave: the master reads EOF when the child's go
        let size = |v: u16| std::num::NonZeroU16::new(v).expect("a non-zero size");
        let parser = vt100::Parser::new(size(ROWS), size(COLS), 0);
        let screen = Arc::new(Mutex::new(parser));
        let feed = Arc::clone(&screen);
        let reader = std::thread::spawn(move || {
            let mut master = File::from(master);
            let mut buf = [0u8; 8192];
            // Reading keeps the child from blocking on a full pty; EIO once every slave closed.
            while let Ok(n @ 1..) = master.read(&mut buf) {
                lock(&feed).process(&buf[..n]);
            }
        });
        Self {
            child,
            screen,
            reader: Some(reader),
        }
    }

    /// The screen's rows, trailing blanks trimmed.
    pub fn capture(&self) -> Vec<String> {
        lock(&self.screen)
            .screen()
            .rows(0, COLS)
            .map(|r| r.trim_end().to_string())
            .collect()
    }

    /// Captures every 100 ms until `ready` holds for a screen; fails naming `what`, with the
    /// last screen, after 60 s.
    pub fn wait_for(&self, what: &str, ready: impl Fn(&[String]) -> bool) -> Vec<String> {
        let mut seen = Vec::new();
        let found = poll_for(Duration::from_secs(60), Duration::from_millis(100), || {
            seen = self.capture();
            ready(&seen).then(|| std::mem::take(&mut seen))
        });
        found.unwrap_or_else(|| panic!("{what}; the screen:\n{}", seen.join("\n")))
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        // The session's process group is the child's pid (setsid): hang all of it up.
        let pgid = self.child.id() as libc::pid_t;
        // SAFETY: a plain kill(2) of our own child's group.
        unsafe {
            libc::kill(-pgid, libc::SIGHUP);
        }
        let _ = self.child.wait();
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }
}

fn lock(p: &Mutex<vt100::Parser>) -> std::sync::MutexGuard<'_, vt100::Parser> {
    p.lock().unwrap_or_else(|e| e.into_inner())
}

/// `(master, slave)` of a new pseudo-terminal of `ROWS`×`COLS`.
fn open_pty() -> (OwnedFd, OwnedFd) {
    let (mut master, mut slave) = (-1, -1);
    let size = libc::winsize {
        ws_row: ROWS,
        ws_col: COLS,
        ws_xpixel: 0,
        ws_ypixel: 0,
    };
    // SAFETY: openpty writes two fds on success; a null name and termios are allowed.
    let rc = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            std::ptr::null_mut(),
            std::ptr::null(),
            &size,
        )
    };
    assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
    // SAFETY: both fds were just opened and are owned by nobody else.
    unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) }
}

pub fn shell_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

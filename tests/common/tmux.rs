//! A terminal for the live-view tests: a detached tmux session with its own server socket, its
//! pane captured as text.

use std::process::Command;
use std::time::{Duration, Instant};

/// A detached tmux session of its own (own server socket), killed on drop: 120×60, tall enough
/// that a run's summary with a list of faults still shows its first line.
pub struct Tmux {
    socket: String,
}

impl Tmux {
    pub fn start(socket: &str, command: &str) -> Self {
        let ok = Command::new("tmux")
            .args([
                "-L",
                socket,
                "new-session",
                "-d",
                "-x",
                "120",
                "-y",
                "60",
                command,
            ])
            .status()
            .expect("tmux is needed for the terminal tests (apt-get install tmux)");
        assert!(ok.success(), "tmux new-session failed");
        Self {
            socket: socket.into(),
        }
    }

    pub fn capture(&self) -> Vec<String> {
        let out = Command::new("tmux")
            .args(["-L", &self.socket, "capture-pane", "-p"])
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(String::from)
            .collect()
    }

    /// Captures until `ready` holds for a screen.
    pub fn wait_for(&self, what: &str, ready: impl Fn(&[String]) -> bool) -> Vec<String> {
        let give_up = Instant::now() + Duration::from_secs(60);
        loop {
            let lines = self.capture();
            if ready(&lines) {
                return lines;
            }
            assert!(
                Instant::now() < give_up,
                "{what}; the screen:\n{}",
                lines.join("\n")
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = Command::new("tmux")
            .args(["-L", &self.socket, "kill-server"])
            .status();
    }
}

pub fn shell_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

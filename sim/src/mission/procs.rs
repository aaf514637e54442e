//! The mission's child processes: started with their output in a log file, watched, and shut
//! down cleanly (SIGINT, as Ctrl-C would, then SIGKILL after a grace period). A child that dies while the
//! mission needs it fails the mission with the tail of its log.

use std::fs::File;
use std::io::{self, Read as _, Seek as _, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::thread;
use std::time::Duration;

/// Lines of a log quoted when its process fails.
pub const TAIL_LINES: usize = 30;

/// Why a child is no good.
#[derive(Debug, thiserror::Error)]
pub enum ProcError {
    /// It could not be started.
    #[error("starting {name} ({program}): {source}")]
    Spawn {
        /// The child's name.
        name: String,
        /// The program.
        program: String,
        /// What went wrong.
        #[source]
        source: io::Error,
    },
    /// Its log file could not be created.
    #[error("creating the log {path}: {source}")]
    Log {
        /// The log.
        path: PathBuf,
        /// What went wrong.
        #[source]
        source: io::Error,
    },
    /// It exited while it was needed.
    #[error("{name} exited ({status}); the end of its log ({log}):\n{tail}")]
    Exited {
        /// The child's name.
        name: String,
        /// How it ended.
        status: ExitStatus,
        /// Its log.
        log: PathBuf,
        /// The last lines of the log.
        tail: String,
    },
}

/// A running child process.
#[derive(Debug)]
pub struct Proc {
    name: String,
    child: Option<Child>,
    log: PathBuf,
}

impl Proc {
    /// Starts `command` with stdin closed and stdout and stderr appended to `log`.
    pub fn spawn(name: &str, mut command: Command, log: &Path) -> Result<Self, ProcError> {
        let file = File::create(log).map_err(|source| ProcError::Log {
            path: log.to_owned(),
            source,
        })?;
        let err = file.try_clone().map_err(|source| ProcError::Log {
            path: log.to_owned(),
            source,
        })?;
        let program = command.get_program().to_string_lossy().into_owned();
        let child = command
            .stdin(Stdio::null())
            .stdout(Stdio::from(file))
            .stderr(Stdio::from(err))
            .spawn()
            .map_err(|source| ProcError::Spawn {
                name: name.to_owned(),
                program,
                source,
            })?;
        Ok(Self {
            name: name.to_owned(),
            child: Some(child),
            log: log.to_owned(),
        })
    }

    /// The child's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Its log file.
    pub fn log(&self) -> &Path {
        &self.log
    }

    /// Its process id, while it runs.
    pub fn id(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// `Ok` while it runs; [`ProcError::Exited`] with its log's tail once it has exited.
    pub fn check(&mut self) -> Result<(), ProcError> {
        let Some(child) = self.child.as_mut() else {
            return Ok(());
        };
        match child.try_wait() {
            Ok(None) | Err(_) => Ok(()),
            Ok(Some(status)) => {
                self.child = None;
                Err(ProcError::Exited {
                    name: self.name.clone(),
                    status,
                    log: self.log.clone(),
                    tail: tail(&self.log, TAIL_LINES),
                })
            }
        }
    }

    /// Asks it to stop (SIGINT, as Ctrl-C in its terminal would) and waits up to `grace` before killing it. Returns how it
    /// ended (`None` if it had already been reaped).
    pub fn stop(&mut self, grace: Duration) -> Option<ExitStatus> {
        let mut child = self.child.take()?;
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        let pid = rustix::process::Pid::from_raw(i32::try_from(child.id()).ok()?);
        if let Some(pid) = pid {
            // A process that ignores or already left is dealt with below.
            let _ = rustix::process::kill_process(pid, rustix::process::Signal::INT);
        }
        let poll = Duration::from_millis(20);
        let mut waited = Duration::ZERO;
        while waited < grace {
            if let Ok(Some(status)) = child.try_wait() {
                return Some(status);
            }
            thread::sleep(poll);
            waited += poll;
        }
        let _ = child.kill();
        child.wait().ok()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(3));
    }
}

/// The last `lines` lines of a text file (lossy UTF-8; at most 64 KiB are read).
pub fn tail(path: &Path, lines: usize) -> String {
    const MAX: u64 = 64 * 1024;
    let Ok(mut f) = File::open(path) else {
        return format!("(no log at {})", path.display());
    };
    let len = f.metadata().map_or(0, |m| m.len());
    if len > MAX {
        let _ = f.seek(SeekFrom::Start(len - MAX));
    }
    let mut buf = Vec::new();
    let _ = f.read_to_end(&mut buf);
    let text = String::from_utf8_lossy(&buf);
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join("\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gta-procs-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_child_that_exits_reports_its_status_and_log_tail() {
        let dir = temp_dir("exit");
        let mut cmd = Command::new("sh");
        cmd.args([
            "-c",
            "for i in 1 2 3 4 5; do echo line $i; done; echo oops >&2; exit 3",
        ]);
        let mut p = Proc::spawn("shell", cmd, &dir.join("shell.log")).unwrap();
        let err = loop {
            match p.check() {
                Ok(()) => thread::sleep(Duration::from_millis(10)),
                Err(e) => break e,
            }
        };
        let text = err.to_string();
        assert!(text.contains("shell exited"), "{text}");
        assert!(text.contains("exit status: 3"), "{text}");
        assert!(text.contains("line 5") && text.contains("oops"), "{text}");
        assert!(p.check().is_ok(), "reported once");
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn stop_interrupts_a_running_child_and_kills_one_that_ignores_sigint() {
        let dir = temp_dir("stop");
        let mut p = Proc::spawn(
            "sleeper",
            {
                let mut c = Command::new("sleep");
                c.arg("30");
                c
            },
            &dir.join("a.log"),
        )
        .unwrap();
        assert!(p.check().is_ok());
        let status = p.stop(Duration::from_secs(5)).unwrap();
        assert!(!status.success(), "ended by a signal: {status}");

        let mut cmd = Command::new("sh");
        cmd.args(["-c", "trap '' INT; echo ready; exec sleep 30"]);
        let mut q = Proc::spawn("stubborn", cmd, &dir.join("b.log")).unwrap();
        // let the shell install its trap
        while !tail(q.log(), 1).contains("ready") {
            thread::sleep(Duration::from_millis(10));
        }
        let status = q.stop(Duration::from_millis(200)).unwrap();
        assert!(!status.success());
        assert!(q.id().is_none());
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn tail_keeps_the_last_lines() {
        let dir = temp_dir("tail");
        let path = dir.join("t.log");
        let text: String = (0..100).map(|i| i.to_string() + "\n").collect();
        std::fs::write(&path, text).unwrap();
        assert_eq!(tail(&path, 3), "97\n98\n99");
        assert!(tail(&dir.join("none"), 3).contains("no log"));
        std::fs::remove_dir_all(dir).ok();
    }
}

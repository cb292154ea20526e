//! `hemirad serve` as a child process: what a user or a container runs, so that it can be killed
//! for real (SIGKILL), restarted on the same data directory, and measured (`/proc/PID/status`).

use super::server::{Service, PATIENCE};
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Command, ExitStatus, Stdio};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

pub struct ChildServer {
    pub addr: SocketAddr,
    child: std::process::Child,
    log: Arc<Mutex<Vec<String>>>,
}

impl Service for ChildServer {
    fn addr(&self) -> SocketAddr {
        self.addr
    }
}

/// The address in the startup line `hemirad serving; submit with POST http://ADDR/v1/jobs`, or a
/// worker's `hemirad worker ready; health at http://ADDR/healthz`.
fn served_addr(line: &str) -> Option<SocketAddr> {
    if let Some(rest) = line.split_once("health at http://") {
        return rest.1.split_once("/healthz")?.0.parse().ok();
    }
    let rest = line.split_once("POST http://")?.1;
    rest.split_once("/v1/jobs")?.0.parse().ok()
}

impl ChildServer {
    /// Starts `hemirad serve --listen 127.0.0.1:0 ARGS…` (with no `HEMIRAD_*` variables from the
    /// environment) and waits until it listens.
    pub fn start(args: &[&str]) -> ChildServer {
        ChildServer::try_start(args)
            .unwrap_or_else(|(status, log)| panic!("the server did not start ({status}):\n{log}"))
    }

    /// Like [`start`](Self::start), but a server that exits instead gives its status and log.
    pub fn try_start(args: &[&str]) -> Result<ChildServer, (String, String)> {
        ChildServer::try_start_as("serve", args)
    }

    /// `hemirad worker --listen 127.0.0.1:0 ARGS…`, started as [`start`](Self::start) starts a server.
    pub fn start_worker(args: &[&str]) -> ChildServer {
        ChildServer::try_start_as("worker", args)
            .unwrap_or_else(|(status, log)| panic!("the worker did not start ({status}):\n{log}"))
    }

    fn try_start_as(command: &str, args: &[&str]) -> Result<ChildServer, (String, String)> {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_hemirad"));
        cmd.arg(command).args(["--listen", "127.0.0.1:0"]).args(args);
        for (k, _) in std::env::vars() {
            if k.starts_with("HEMIRAD_") {
                cmd.env_remove(k);
            }
        }
        cmd.env("RUST_LOG", "info").stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::piped());
        let mut child = cmd.spawn().expect("cannot start hemirad");
        let stderr = child.stderr.take().expect("piped stderr");
        let log = Arc::new(Mutex::new(Vec::new()));
        let (tx, rx) = mpsc::channel();
        {
            let log = log.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                    if let Some(addr) = served_addr(&line) {
                        let _ = tx.send(addr);
                    }
                    log.lock().unwrap().push(line);
                }
            });
        }
        let t = Instant::now();
        loop {
            if let Ok(addr) = rx.recv_timeout(Duration::from_millis(20)) {
                return Ok(ChildServer { addr, child, log });
            }
            if let Ok(Some(status)) = child.try_wait() {
                // Let the reader thread collect the last lines.
                std::thread::sleep(Duration::from_millis(100));
                let text = log.lock().unwrap().join("\n");
                return Err((status.to_string(), text));
            }
            assert!(t.elapsed() < PATIENCE, "the server never said where it listens");
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Everything the server has logged so far.
    pub fn log(&self) -> String {
        self.log.lock().unwrap().join("\n")
    }

    /// SIGKILL: no shutdown, no flushing, as a crash or the OOM killer would.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM (through `kill`, as `docker stop` sends it), then waits for the exit.
    pub fn terminate(&mut self) -> ExitStatus {
        let sent = Command::new("kill").args(["-TERM", &self.pid().to_string()]).status().expect("kill(1)");
        assert!(sent.success());
        let t = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                return status;
            }
            assert!(t.elapsed() < PATIENCE, "the server ignored SIGTERM");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// A field of `/proc/PID/status` in KiB (`VmRSS`, `VmHWM`: resident now, and at its peak).
    pub fn status_kib(&self, field: &str) -> u64 {
        let text = std::fs::read_to_string(format!("/proc/{}/status", self.pid())).expect("/proc/PID/status");
        text.lines()
            .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
            .and_then(|v| v.split_whitespace().next()?.parse().ok())
            .unwrap_or_else(|| panic!("no {field} in /proc/PID/status"))
    }
}

impl Drop for ChildServer {
    fn drop(&mut self) {
        self.kill();
    }
}

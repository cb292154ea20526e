//! A throwaway PostgreSQL cluster for the tests that need one: Debian's `postgresql` binaries,
//! `initdb` in a temporary folder, `pg_ctl` listening on a unix socket only (no TCP), stopped when
//! the cluster is dropped. PostgreSQL refuses to run as root, so as root (CI) every command runs as
//! the package's `postgres` user (`runuser -u postgres --`) in a folder that user owns.
//!
//! Without PostgreSQL these tests skip with a message, unless `HEMIRAD_PG_TESTS=require` (which
//! `.ci/run` sets): then a cluster that cannot start fails them.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Set to `require` to fail, not skip, when no cluster can start.
pub const REQUIRE: &str = "HEMIRAD_PG_TESTS";

pub struct Cluster {
    dir: tempfile::TempDir,
    bin: PathBuf,
    /// Run commands as this user (`postgres` when the tests run as root).
    user: Option<String>,
}

/// The newest `/usr/lib/postgresql/N/bin` with `pg_ctl`, or one on the `PATH`.
fn pg_bin() -> Option<PathBuf> {
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let v = e.file_name().to_str()?.parse::<u32>().ok()?;
            let bin = e.path().join("bin");
            bin.join("pg_ctl").is_file().then_some((v, bin))
        })
        .collect();
    versions.sort();
    if let Some((_, bin)) = versions.pop() {
        return Some(bin);
    }
    let which = Command::new("sh").args(["-c", "command -v pg_ctl"]).output().ok()?;
    let p = PathBuf::from(String::from_utf8_lossy(&which.stdout).trim());
    p.parent().filter(|_| which.status.success()).map(Path::to_path_buf)
}

fn is_root() -> bool {
    Command::new("id").arg("-u").output().is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

impl Cluster {
    /// A new cluster, started; `None` (after saying why) if PostgreSQL is not installed or does not
    /// start, unless [`REQUIRE`] asks for a failure instead.
    pub fn start() -> Option<Cluster> {
        match Cluster::try_start() {
            Ok(c) => Some(c),
            Err(why) if std::env::var(REQUIRE).as_deref() == Ok("require") => {
                panic!("PostgreSQL is required ({REQUIRE}=require) and cannot start: {why}")
            }
            Err(why) => {
                eprintln!("skipped: no PostgreSQL cluster ({why}); set {REQUIRE}=require to fail instead");
                None
            }
        }
    }

    fn try_start() -> Result<Cluster, String> {
        let bin = pg_bin().ok_or("no pg_ctl (Debian: apt-get install postgresql)")?;
        let user = is_root().then(|| "postgres".to_owned());
        let dir = tempfile::Builder::new().prefix("hemirad-pg-").tempdir().map_err(|e| e.to_string())?;
        let cluster = Cluster { dir, bin, user };
        if let Some(u) = &cluster.user {
            let chown = Command::new("chown").args(["-R", u]).arg(cluster.dir.path()).output();
            check(chown, "chown")?;
        }
        let data = cluster.data();
        let init = cluster
            .command("initdb")
            .args(["-A", "trust", "-U", "postgres", "--no-sync", "-E", "UTF8", "-D"])
            .arg(&data)
            .output();
        check(init, "initdb")?;
        cluster.pg_ctl("start")?;
        Ok(cluster)
    }

    /// A command of the PostgreSQL binaries, as the cluster's user.
    fn command(&self, tool: &str) -> Command {
        let path = self.bin.join(tool);
        match &self.user {
            Some(u) => {
                let mut c = Command::new("runuser");
                c.args(["-u", u, "--"]).arg(path);
                c
            }
            None => Command::new(path),
        }
    }

    fn data(&self) -> PathBuf {
        self.dir.path().join("data")
    }

    /// The folder of the cluster's unix socket.
    pub fn socket_dir(&self) -> &Path {
        self.dir.path()
    }

    fn pg_ctl(&self, action: &str) -> Result<(), String> {
        let opts = format!(
            "-c listen_addresses='' -k {} -c fsync=off -c synchronous_commit=off -c full_page_writes=off -c max_connections=200",
            self.socket_dir().display()
        );
        let mut c = self.command("pg_ctl");
        c.args(["-D"])
            .arg(self.data())
            .args(["-l"])
            .arg(self.dir.path().join("log"))
            .args(["-w", "-t", "60", "-o", &opts]);
        if action == "stop" || action == "restart" {
            c.args(["-m", "fast"]);
        }
        check(c.arg(action).output(), &format!("pg_ctl {action}"))
    }

    /// Stops the server (fast shutdown: connections are closed) and starts it again.
    pub fn restart(&self) {
        self.pg_ctl("restart").expect("the cluster restarts");
    }

    pub fn stop(&self) {
        self.pg_ctl("stop").expect("the cluster stops");
    }

    pub fn start_again(&self) {
        self.pg_ctl("start").expect("the cluster starts again");
    }

    /// A libpq URL of database `db` over the unix socket.
    pub fn url(&self, db: &str) -> String {
        format!("postgresql:///{db}?host={}&user=postgres", self.socket_dir().display())
    }

    /// A new, empty database; its URL.
    pub fn database(&self) -> String {
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let name = format!("hemirad_{}_{}", std::process::id(), NEXT.fetch_add(1, Ordering::SeqCst));
        self.sql("postgres", &format!("CREATE DATABASE {name}"));
        self.url(&name)
    }

    /// Runs `sql` in database `db` with psql; its output, unaligned and without headers.
    pub fn sql(&self, db: &str, sql: &str) -> String {
        let out = self
            .command("psql")
            .args(["-X", "-q", "-A", "-t", "-v", "ON_ERROR_STOP=1", "-h"])
            .arg(self.socket_dir())
            .args(["-U", "postgres", "-d", db, "-c", sql])
            .output()
            .expect("psql runs");
        assert!(out.status.success(), "psql {sql:?}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).trim().to_owned()
    }

    /// The database name in one of this cluster's URLs.
    pub fn db_of(url: &str) -> &str {
        url.trim_start_matches("postgresql:///").split('?').next().unwrap_or("")
    }
}

fn check(out: std::io::Result<Output>, what: &str) -> Result<(), String> {
    let out = out.map_err(|e| format!("{what}: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("{what} failed: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let mut c = self.command("pg_ctl");
        let _ = c.args(["-D"]).arg(self.data()).args(["-m", "immediate", "-w", "stop"]).output();
    }
}

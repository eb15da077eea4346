//! What the swarm tests (`tests/swarm.rs`, `tests/swarm_nodes.rs`) share: this engine's swarm
//! membership, a stack's removal and what it leaves, the stack's secrets (the token and TLS).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::{repo_root, run, text};

/// Runs `cmd`, panicking with its output unless it succeeds; its stdout, trimmed.
pub fn ok(cmd: &mut Command) -> String {
    let out = run(cmd);
    assert!(out.status.success(), "{cmd:?}: {}", text(&out));
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

/// `docker ARGS` against this host's engine.
pub fn docker(args: &[&str]) -> Command {
    let mut c = Command::new("docker");
    c.args(args);
    c
}

/// This engine in a swarm for as long as it lives: initialized only if no swarm was active, and
/// then left again (with the gateway bridge the swarm made, if there was none before). One at a
/// time in this process, so that two tests never init or leave under each other.
pub struct Membership {
    pub node: String,
    pub we_initialized: bool,
    had_gwbridge: bool,
    _turn: MutexGuard<'static, ()>,
}

static TURN: Mutex<()> = Mutex::new(());

fn swarm_state() -> String {
    ok(&mut docker(&[
        "info",
        "--format",
        "{{.Swarm.LocalNodeState}}",
    ]))
}

/// This engine in a swarm: the active one, or a single-node swarm made for the test.
pub fn join_swarm() -> Membership {
    // a test that failed holding it poisons it; the next one may still run
    let turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    let active = swarm_state() == "active";
    let had_gwbridge = has_gwbridge();
    if !active {
        ok(&mut docker(&[
            "swarm",
            "init",
            "--advertise-addr",
            "127.0.0.1",
        ]));
    }
    membership(!active, had_gwbridge, turn)
}

/// A new swarm with this engine as its manager, advertised on `addr` (`extra`: more `swarm
/// init` flags), or why not: an active swarm is the user's, and other engines must not join it.
pub fn init_swarm(addr: &str, extra: &[&str]) -> Result<Membership, String> {
    let turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    let state = swarm_state();
    if state != "inactive" {
        return Err(format!(
            "this engine's swarm state is {state:?}, not inactive"
        ));
    }
    let had_gwbridge = has_gwbridge();
    let mut args = vec!["swarm", "init", "--advertise-addr", addr];
    args.extend_from_slice(extra);
    ok(&mut docker(&args));
    Ok(membership(true, had_gwbridge, turn))
}

fn has_gwbridge() -> bool {
    run(&mut docker(&["network", "inspect", "docker_gwbridge"]))
        .status
        .success()
}

fn membership(
    we_initialized: bool,
    had_gwbridge: bool,
    turn: MutexGuard<'static, ()>,
) -> Membership {
    let node = ok(&mut docker(&["info", "--format", "{{.Swarm.NodeID}}"]));
    Membership {
        node,
        we_initialized,
        had_gwbridge,
        _turn: turn,
    }
}

impl Drop for Membership {
    fn drop(&mut self) {
        if self.we_initialized {
            let _ = run(&mut docker(&["swarm", "leave", "--force"]));
            if !self.had_gwbridge {
                let _ = run(&mut docker(&["network", "rm", "docker_gwbridge"]));
            }
        }
    }
}

/// Removes the stack and everything of it: services, then (once their tasks are gone) its
/// containers, networks and the named volumes; returns what is still there after `timeout`.
/// A replicated job's finished containers outlive `docker stack rm` (moby/moby#42789), so they
/// are removed by the stack's label.
pub fn remove_stack(stack: &str, volumes: &[&str], timeout: Duration) -> Vec<String> {
    let _ = run(&mut docker(&["stack", "rm", stack]));
    let deadline = Instant::now() + timeout;
    loop {
        let left = left_behind(stack);
        if left.is_empty() || Instant::now() > deadline {
            return left;
        }
        if !left.iter().any(|l| l.starts_with("service ")) {
            let label = format!("label=com.docker.stack.namespace={stack}");
            let ids = run(&mut docker(&["ps", "-aq", "--filter", &label]));
            for id in String::from_utf8_lossy(&ids.stdout).split_whitespace() {
                let _ = run(&mut docker(&["rm", "--force", id]));
            }
            for v in volumes {
                let _ = run(&mut docker(&["volume", "rm", &format!("{stack}_{v}")]));
            }
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// The stack's services, containers, networks and volumes that still exist.
pub fn left_behind(stack: &str) -> Vec<String> {
    let filter = format!("name={stack}_");
    let label = format!("label=com.docker.stack.namespace={stack}");
    let mut left = Vec::new();
    for (what, list) in [
        ("service", &["service", "ls", "-q", "--filter", &filter][..]),
        ("container", &["ps", "-aq", "--filter", &label][..]),
        ("network", &["network", "ls", "-q", "--filter", &filter][..]),
        ("volume", &["volume", "ls", "-q", "--filter", &filter][..]),
    ] {
        let out = run(&mut docker(list));
        left.extend(
            String::from_utf8_lossy(&out.stdout)
                .lines()
                .filter(|l| !l.trim().is_empty())
                .map(|l| format!("{what} {l}")),
        );
    }
    left
}

/// A folder of the test's own under the system temp dir for the containers to bind, removed when
/// its guard drops; 0755 (as `create_dir_all` makes them) rather than tempfile's 0700.
pub fn container_dir(prefix: &str) -> tempfile::TempDir {
    use std::os::unix::fs::PermissionsExt;
    tempfile::Builder::new()
        .prefix(prefix)
        .permissions(std::fs::Permissions::from_mode(0o755))
        .tempdir()
        .unwrap()
}

/// The containers' user (10001) made owner of `path`.
pub fn chown_to_containers(path: &Path) {
    let c_path = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
    // SAFETY: chown(2) on a path of our own
    assert_eq!(
        unsafe { libc::chown(c_path.as_ptr(), 10001, 10001) },
        0,
        "chown {}",
        path.display()
    );
}

/// The secrets a stack reads, removed when this drops (after the stack, which holds them).
pub struct Secrets {
    names: Vec<String>,
    /// Where tls-secrets.sh left the CA and the certificate; gone with the guard.
    pub tls_dir: tempfile::TempDir,
}

impl Secrets {
    /// The token secret `token_name` and the TLS secrets `<tls_prefix>_{ca,cert,key}`, made the
    /// way a user makes them (`deploy/swarm/tls-secrets.sh`).
    pub fn create(token_name: &str, token: &str, tls_prefix: &str) -> Secrets {
        let mut secrets = Secrets {
            names: Vec::new(),
            tls_dir: tempfile::tempdir().unwrap(),
        };
        let mut create = docker(&["secret", "create", token_name, "-"]);
        let mut child = create
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        {
            use std::io::Write;
            child
                .stdin
                .take()
                .unwrap()
                .write_all(token.as_bytes())
                .unwrap();
        }
        assert!(
            child.wait().unwrap().success(),
            "secret create {token_name}"
        );
        secrets.names.push(token_name.to_string());
        for part in ["ca", "cert", "key"] {
            secrets.names.push(format!("{tls_prefix}_{part}"));
        }
        ok(
            Command::new(repo_root().join("deploy/swarm/tls-secrets.sh"))
                .arg("--dir")
                .arg(secrets.tls_dir.path())
                .args(["--prefix", tls_prefix, "--days", "2"]),
        );
        secrets
    }

    /// The CA's certificate, for the test's own clients.
    pub fn ca_pem(&self) -> Vec<u8> {
        std::fs::read(self.tls_dir.path().join("ca.pem")).expect("ca.pem")
    }

    pub fn ca_path(&self) -> PathBuf {
        self.tls_dir.path().join("ca.pem")
    }
}

impl Drop for Secrets {
    fn drop(&mut self) {
        for n in &self.names {
            let _ = run(&mut docker(&["secret", "rm", n]));
        }
    }
}

/// The last `lines` log lines of each of the stack's `services`, for a failing test's output.
pub fn dump_service_logs(stack: &str, services: &[&str], lines: u32) {
    for svc in services {
        // a node that is down would keep `docker service logs` waiting
        let out = run(Command::new("timeout").args([
            "30",
            "docker",
            "service",
            "logs",
            "--tail",
            &lines.to_string(),
            &format!("{stack}_{svc}"),
        ]));
        eprintln!("---- {svc} ----\n{}", text(&out));
    }
}

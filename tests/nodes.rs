//! The machinery of a multi-node Docker Swarm on one machine (`tests/swarm_nodes.rs`): this
//! host's engine as the manager, and worker engines each in a network namespace of its own
//! (own data and exec roots, socket, cgroup parent and hostname) on a private bridge; what
//! makes them, what removes them (also the leftovers of a run that was killed), and the swarm
//! queries the test asks.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::stack::*;
use crate::*;

pub const WORKERS: [&str; 2] = ["w1", "w2"];
pub const BRIDGE: &str = "mscvswbr0";
/// The workers' data roots, `<this>/<worker>`, and their exec roots and sockets.
pub const DATA_ROOT: &str = "/var/lib/mscv-swarm-nodes";
pub const EXEC_ROOT: &str = "/run/mscv-swarm-nodes";
/// The comment of the firewall rule that lets the workers reach each other across the bridge.
pub const FW_COMMENT: &str = "mscv-swarm-nodes";
/// The manager's node label that marks a swarm this test made (its value: the test's pid).
pub const TEST_LABEL: &str = "mscv.test.nodes";
pub const IMAGE_REPO: &str = "mscv-nodes-test";
pub const PARTITION: Duration = Duration::from_secs(15);
/// The heartbeat while nodes must be declared down quickly (node loss), and while a cut link
/// must not get a node declared down (partition: the grace is three heartbeats).
pub const FAST_HEARTBEAT: &str = "3s";
pub const SLOW_HEARTBEAT: &str = "20s";

pub fn ns(w: &str) -> String {
    format!("mscv-swarm-{w}")
}
pub fn host_if(w: &str) -> String {
    format!("mscvsw{w}h")
}
pub fn peer_if(w: &str) -> String {
    format!("mscvsw{w}n")
}
pub fn cgroup_parent(w: &str) -> String {
    format!("/mscv-swarm-{w}")
}
pub fn data_root(w: &str) -> PathBuf {
    Path::new(DATA_ROOT).join(w)
}
pub fn exec_root(w: &str) -> PathBuf {
    Path::new(EXEC_ROOT).join(w)
}
pub fn sock(w: &str) -> String {
    format!("unix://{EXEC_ROOT}/{w}.sock")
}
pub fn pidfile(w: &str) -> PathBuf {
    Path::new(EXEC_ROOT).join(format!("{w}.pid"))
}

/// `docker ARGS` against worker `w`'s engine.
pub fn wdocker(w: &str, args: &[&str]) -> Command {
    let mut c = Command::new("docker");
    c.arg("-H").arg(sock(w)).args(args);
    c
}

pub fn cmd(program: &str, args: &[&str]) -> std::process::Output {
    run(Command::new(program).args(args))
}

pub fn cmd_ok(program: &str, args: &[&str]) -> String {
    ok(Command::new(program).args(args))
}

/// Why the test cannot run here, or `None` when it can.
pub fn missing_prerequisite() -> Option<String> {
    // SAFETY: geteuid(2) reads a number
    if unsafe { libc::geteuid() } != 0 {
        return Some("not root (engines in network namespaces need it)".into());
    }
    for tool in [
        "ip",
        "nsenter",
        "unshare",
        "dockerd",
        "fuse-overlayfs",
        "iptables",
    ] {
        if !cmd("sh", &["-c", &format!("command -v {tool}")])
            .status
            .success()
        {
            return Some(format!("{tool} is not installed"));
        }
    }
    None
}

/// The processes of worker `w`: those in its network namespace (its engine, containerd, the
/// shims, fuse-overlayfs) and those under its cgroup parent (its containers, each in a namespace
/// of its own).
pub fn node_pids(w: &str) -> Vec<u32> {
    use std::os::unix::fs::MetadataExt;
    let net = std::fs::metadata(format!("/run/netns/{}", ns(w)))
        .ok()
        .map(|m| format!("net:[{}]", m.ino()));
    let cgroup = format!(":{}/", cgroup_parent(w));
    let cgroup_end = format!(":{}", cgroup_parent(w));
    let me = std::process::id();
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        if pid == me {
            continue;
        }
        let in_net = net.as_ref().is_some_and(|n| {
            std::fs::read_link(format!("/proc/{pid}/ns/net"))
                .is_ok_and(|l| l.to_string_lossy() == n.as_str())
        });
        let in_cgroup = std::fs::read_to_string(format!("/proc/{pid}/cgroup")).is_ok_and(|c| {
            c.lines()
                .any(|l| l.contains(&cgroup) || l.ends_with(&cgroup_end))
        });
        if (in_net || in_cgroup) && alive(pid) {
            out.push(pid);
        }
    }
    out
}

/// SIGKILLs every process of worker `w` at once, as a machine that loses power; `true` once
/// none is left.
pub fn kill_node(w: &str, timeout: Duration) -> bool {
    let deadline = Instant::now() + timeout;
    loop {
        let pids = node_pids(w);
        if pids.is_empty() {
            return true;
        }
        if Instant::now() > deadline {
            return false;
        }
        for pid in pids {
            kill9(pid);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Mount points at or under `root`, deepest first.
pub fn mounts_under(root: &Path) -> Vec<String> {
    let info = std::fs::read_to_string("/proc/self/mountinfo").unwrap_or_default();
    let root = root.to_string_lossy().into_owned();
    let mut m: Vec<String> = info
        .lines()
        .filter_map(|l| l.split(' ').nth(4))
        .filter(|p| *p == root || p.starts_with(&format!("{root}/")))
        .map(str::to_string)
        .collect();
    m.sort_by_key(|p| std::cmp::Reverse(p.len()));
    m.dedup();
    m
}

/// Everything of worker `w` gone: its engine (stopped, then killed with whatever else of it
/// runs), its mounts (dockerd bind-mounts its roots on themselves; `rm` fails until they are
/// unmounted), roots, cgroups, namespace and link.
pub fn remove_worker(w: &str) {
    if let Some(pid) = std::fs::read_to_string(pidfile(w))
        .ok()
        .and_then(|p| p.trim().parse::<u32>().ok())
        .filter(|&p| alive(p))
    {
        terminate(pid);
        // dockerd stops its containers on SIGTERM; what is left after that is killed
        let deadline = Instant::now() + Duration::from_secs(20);
        while alive(pid) && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    kill_node(w, Duration::from_secs(20));
    for root in [exec_root(w), data_root(w)] {
        for m in mounts_under(&root) {
            let _ = cmd("umount", &["-l", &m]);
        }
        let _ = std::fs::remove_dir_all(&root);
    }
    for f in [pidfile(w), PathBuf::from(format!("{EXEC_ROOT}/{w}.sock"))] {
        let _ = std::fs::remove_file(f);
    }
    let _ = std::fs::remove_file(Path::new(DATA_ROOT).join(format!("{w}.log")));
    // the cgroup parent's folders, deepest first, in every hierarchy
    for hierarchy in std::fs::read_dir("/sys/fs/cgroup")
        .into_iter()
        .flatten()
        .flatten()
    {
        let top = hierarchy
            .path()
            .join(cgroup_parent(w).trim_start_matches('/'));
        let mut dirs = vec![];
        let mut stack = vec![top];
        while let Some(d) = stack.pop() {
            if !d.is_dir() {
                continue;
            }
            for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
                if e.path().is_dir() {
                    stack.push(e.path());
                }
            }
            dirs.push(d);
        }
        for d in dirs.iter().rev() {
            let _ = std::fs::remove_dir(d);
        }
    }
    let _ = cmd("ip", &["netns", "del", &ns(w)]);
    let _ = cmd("ip", &["link", "del", &host_if(w)]);
}

/// The bridge, its firewall rule and every worker gone: a clean slate before the test, the
/// same undone after it.
pub fn remove_nodes() {
    for w in WORKERS {
        remove_worker(w);
    }
    let _ = cmd("ip", &["link", "del", BRIDGE]);
    while cmd("iptables", &fw_rule("-D")).status.success() {}
    let _ = std::fs::remove_file(Path::new(DATA_ROOT).join("daemon.json"));
    let _ = std::fs::remove_dir(DATA_ROOT);
    let _ = std::fs::remove_dir(EXEC_ROOT);
}

pub fn fw_rule(op: &str) -> Vec<&str> {
    let mut r = vec![op, "FORWARD"];
    if op == "-I" {
        r.push("1");
    }
    r.extend_from_slice(&[
        "-i",
        BRIDGE,
        "-o",
        BRIDGE,
        "-m",
        "comment",
        "--comment",
        FW_COMMENT,
        "-j",
        "ACCEPT",
    ]);
    r
}

/// A swarm an earlier, killed run of this test made on this engine (the manager's label names a
/// pid that is gone) is left, with its gateway bridge; images it tagged are removed.
pub fn remove_stale_swarm() {
    let label = run(&mut docker(&[
        "node",
        "inspect",
        "self",
        "--format",
        &format!("{{{{index .Spec.Labels \"{TEST_LABEL}\"}}}}"),
    ]));
    if let Some(pid) = String::from_utf8_lossy(&label.stdout)
        .trim()
        .parse::<u32>()
        .ok()
        .filter(|&p| !alive(p))
    {
        eprintln!("swarm nodes: leaving the swarm an earlier run (pid {pid}) left behind");
        let _ = run(&mut docker(&["swarm", "leave", "--force"]));
        let _ = run(&mut docker(&["network", "rm", "docker_gwbridge"]));
    }
    let images = run(&mut docker(&[
        "images",
        IMAGE_REPO,
        "--format",
        "{{.Repository}}:{{.Tag}}",
    ]));
    for image in String::from_utf8_lossy(&images.stdout).lines() {
        let pid = image
            .rsplit(':')
            .next()
            .and_then(|t| t.split('-').next())
            .and_then(|p| p.parse::<u32>().ok());
        if pid.is_some_and(|p| !alive(p)) {
            let _ = run(&mut docker(&["image", "rm", "--force", image]));
        }
    }
}

/// A 10.231.x.0/24 that no address or route of this host mentions.
pub fn free_subnet() -> Result<String, String> {
    let used = format!(
        "{}{}",
        text(&cmd("ip", &["-4", "-o", "addr", "show"])),
        text(&cmd("ip", &["-4", "route", "show", "table", "all"]))
    );
    (200..=250u8)
        .rev()
        .map(|x| format!("10.231.{x}"))
        .find(|net| !used.contains(&format!("{net}.")))
        .ok_or_else(|| "every 10.231.200-250.0/24 is in use on this host".into())
}

/// The bridge, the workers' namespaces and engines; removes all of it when dropped.
pub struct Nodes {
    net: String,
    engines: Vec<Child>,
}

impl Nodes {
    pub fn manager_addr(&self) -> String {
        format!("{}.1", self.net)
    }
    pub fn addr(&self, w: &str) -> String {
        let i = WORKERS.iter().position(|&x| x == w).unwrap();
        format!("{}.{}", self.net, 11 + i)
    }
}

impl Drop for Nodes {
    fn drop(&mut self) {
        for w in WORKERS {
            let _ = run(wdocker(w, &["swarm", "leave", "--force"]).stderr(Stdio::null()));
        }
        remove_nodes();
        for e in &mut self.engines {
            let _ = e.kill();
            let _ = e.wait();
        }
    }
}

/// The bridge on this host and a namespace per worker linked to it, with a Docker engine in
/// each; or why not.
pub fn make_nodes() -> Result<Nodes, String> {
    remove_nodes();
    let net = free_subnet()?;
    let mut nodes = Nodes {
        net,
        engines: Vec::new(),
    };
    let ip = |args: &[&str]| -> Result<(), String> {
        let out = cmd("ip", args);
        if out.status.success() {
            Ok(())
        } else {
            Err(format!("ip {}: {}", args.join(" "), text(&out).trim()))
        }
    };
    ip(&["link", "add", BRIDGE, "type", "bridge"])?;
    ip(&[
        "addr",
        "add",
        &format!("{}/24", nodes.manager_addr()),
        "dev",
        BRIDGE,
    ])?;
    ip(&["link", "set", BRIDGE, "up"])?;
    // bridged traffic passes the host's FORWARD chain (br_netfilter), whose policy Docker sets to
    // DROP: without this the workers would not reach each other
    let fw = cmd("iptables", &fw_rule("-I"));
    if !fw.status.success() {
        return Err(format!("iptables: {}", text(&fw).trim()));
    }
    std::fs::create_dir_all(DATA_ROOT).map_err(|e| e.to_string())?;
    std::fs::create_dir_all(EXEC_ROOT).map_err(|e| e.to_string())?;
    // the host's /etc/docker/daemon.json sets data-root and storage-driver, and dockerd refuses
    // flags that repeat a file's settings
    let config = Path::new(DATA_ROOT).join("daemon.json");
    std::fs::write(&config, "{}").map_err(|e| e.to_string())?;
    for w in WORKERS {
        let (n, h, p, addr) = (ns(w), host_if(w), peer_if(w), nodes.addr(w));
        ip(&["netns", "add", &n])?;
        ip(&["link", "add", &h, "type", "veth", "peer", "name", &p])?;
        ip(&["link", "set", &h, "master", BRIDGE])?;
        ip(&["link", "set", &h, "up"])?;
        ip(&["link", "set", &p, "netns", &n])?;
        let inside = |args: &[&str]| {
            let mut all = vec!["-n", n.as_str()];
            all.extend_from_slice(args);
            ip(&all)
        };
        inside(&["addr", "add", &format!("{addr}/24"), "dev", &p])?;
        inside(&["link", "set", &p, "up"])?;
        inside(&["link", "set", "lo", "up"])?;
        inside(&["route", "add", "default", "via", &nodes.manager_addr()])?;
        let log = std::fs::File::create(Path::new(DATA_ROOT).join(format!("{w}.log")))
            .map_err(|e| e.to_string())?;
        // nsenter, not `ip netns exec`: that remounts /sys, and dockerd then finds no devices
        // cgroup; a UTS namespace of its own gives the node its own hostname in `docker node ls`
        let engine = Command::new("nsenter")
            .arg(format!("--net=/run/netns/{n}"))
            .args(["--", "unshare", "--uts", "--", "sh", "-c"])
            .arg("hostname \"$0\" && exec dockerd \"$@\"")
            .arg(format!("mscv-{w}"))
            .arg("--config-file")
            .arg(&config)
            .arg("--data-root")
            .arg(data_root(w))
            .arg("--exec-root")
            .arg(exec_root(w))
            .arg("--pidfile")
            .arg(pidfile(w))
            .args(["-H", &sock(w)])
            .args(["--bridge=none", "--iptables=false", "--ip-masq=false"])
            .arg(format!("--cgroup-parent={}", cgroup_parent(w)))
            // the host engine's driver: with vfs every container's / is mode 0700, and the
            // image's non-root user could not start a shell
            .arg("--storage-driver=fuse-overlayfs")
            .stdin(Stdio::null())
            .stdout(log.try_clone().map_err(|e| e.to_string())?)
            .stderr(log)
            .spawn()
            .map_err(|e| format!("nsenter dockerd: {e}"))?;
        nodes.engines.push(engine);
    }
    for w in WORKERS {
        let deadline = Instant::now() + Duration::from_secs(60);
        while !run(&mut wdocker(w, &["info"])).status.success() {
            if Instant::now() > deadline {
                return Err(format!(
                    "the engine of {w} did not answer within 60 s:\n{}",
                    tail(&Path::new(DATA_ROOT).join(format!("{w}.log")))
                ));
            }
            std::thread::sleep(Duration::from_millis(300));
        }
    }
    Ok(nodes)
}

/// One task of a service, from `docker inspect` of the task.
#[derive(Debug, Clone)]
pub struct Task {
    pub id: String,
    pub node: String,
    pub slot: u64,
    pub state: String,
    pub desired: String,
    pub image: String,
}

pub fn tasks(service: &str) -> Vec<Task> {
    let ids = run(&mut docker(&["service", "ps", "-q", "--no-trunc", service]));
    let ids: Vec<String> = String::from_utf8_lossy(&ids.stdout)
        .split_whitespace()
        .map(str::to_string)
        .collect();
    if ids.is_empty() {
        return Vec::new();
    }
    let mut args = vec![
        "inspect",
        "--type",
        "task",
        "--format",
        "{{.ID}}|{{.NodeID}}|{{.Slot}}|{{.Status.State}}|{{.DesiredState}}|{{.Spec.ContainerSpec.Image}}",
    ];
    args.extend(ids.iter().map(String::as_str));
    let out = run(&mut docker(&args));
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split('|').collect();
            Some(Task {
                id: f.first()?.to_string(),
                node: f.get(1)?.to_string(),
                slot: f.get(2)?.parse().ok()?,
                state: f.get(3)?.to_string(),
                desired: f.get(4)?.to_string(),
                image: f.get(5)?.to_string(),
            })
        })
        .collect()
}

pub fn running(service: &str) -> Vec<Task> {
    tasks(service)
        .into_iter()
        .filter(|t| t.state == "running" && t.desired == "running")
        .collect()
}

pub fn node_state(id: &str) -> String {
    String::from_utf8_lossy(
        &run(&mut docker(&[
            "node",
            "inspect",
            id,
            "--format",
            "{{.Status.State}}",
        ]))
        .stdout,
    )
    .trim()
    .to_string()
}

/// Time to load `image` into worker `w` from this engine, without a registry.
pub fn load_image(w: &str, image: &str) -> Duration {
    let start = Instant::now();
    cmd_ok(
        "sh",
        &[
            "-c",
            &format!("docker save {image} | docker -H {} load -q", sock(w)),
        ],
    );
    start.elapsed()
}

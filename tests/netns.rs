//! Several hosts, simulated: remote actors in network namespaces of their own, each behind a
//! veth pair whose links are rate-limited (`tc ... tbf`; netem's delay too where the kernel has
//! it), train with a `learner --actors 1` cluster on the host over gRPC. One namespace's link
//! goes down for 10 s: training goes on with the others, its actor reconnects once the link is
//! back, and at the end replay holds exactly the segments and steps each actor says it made,
//! nothing lost and nothing twice.
//!
//! Needs root and iproute2. Where namespaces cannot be made the test says so and passes, unless
//! `MSCV_REQUIRE_NETNS` is set (CI sets it).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mscv_tests::*;

const LINK_DOWN: Duration = Duration::from_secs(10);
const RECONNECT_GOAL: Duration = Duration::from_secs(5);
const TOKEN: &str = "netns-s3cret";

fn ip(args: &[&str]) -> std::process::Output {
    run(Command::new("ip").args(args))
}

fn ip_ok(args: &[&str]) {
    let out = ip(args);
    assert!(
        out.status.success(),
        "ip {}: {}",
        args.join(" "),
        text(&out)
    );
}

fn tc(args: &[&str]) -> std::process::Output {
    run(Command::new("tc").args(args))
}

/// One simulated host: a namespace, and the veth pair to it (`host_if` on the host side,
/// `peer_if` inside), on a 10.`subnet`.0.0/24 of its own.
struct Host {
    ns: String,
    host_if: String,
    host_addr: String,
}

/// The test's namespaces; removing a namespace removes its end of the veth pair and with it the
/// host's end, also after a failure.
struct Hosts(Vec<Host>);

impl Drop for Hosts {
    fn drop(&mut self) {
        for h in &self.0 {
            let _ = ip(&["netns", "del", &h.ns]);
            let _ = ip(&["link", "del", &h.host_if]);
        }
    }
}

/// Namespaces an earlier run of this test left behind when it was killed (its pid is gone).
fn remove_stale_namespaces() {
    let out = ip(&["netns", "list"]);
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        let Some(pid) = name
            .strip_prefix("mscv-it-")
            .and_then(|r| r.split('-').next())
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if !alive(pid) {
            let _ = ip(&["netns", "del", name]);
        }
    }
}

/// Whether `tc qdisc ... netem` works here (some kernels lack the module).
fn netem_available(dev: &str, ns: &str) -> bool {
    let ok = run(Command::new("ip").args([
        "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "handle", "1:", "netem",
        "delay", "2ms",
    ]))
    .status
    .success();
    if ok {
        let _ = run(Command::new("ip").args([
            "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root",
        ]));
    }
    ok
}

/// Second octets `s` of 10.s.0.0/24 networks that no address or route on this host mentions,
/// highest first, so the test's links never shadow a network the machine already uses (a VPN, a
/// container bridge, another run of this test).
fn free_subnets(n: usize) -> Result<Vec<u8>, String> {
    let used = format!(
        "{}{}",
        text(&ip(&["-4", "-o", "addr", "show"])),
        text(&ip(&["-4", "route", "show", "table", "all"]))
    );
    let free: Vec<u8> = (100..=250u8)
        .rev()
        .filter(|s| !used.contains(&format!("10.{s}.")))
        .take(n)
        .collect();
    if free.len() < n {
        return Err(format!(
            "fewer than {n} of 10.100-250.0.0/24 are unused on this host"
        ));
    }
    Ok(free)
}

/// `n` namespaces with limited links, or `None` (and why) where they cannot be made.
fn make_hosts(n: usize) -> Result<Hosts, String> {
    remove_stale_namespaces();
    let pid = std::process::id();
    let subnets = free_subnets(n)?;
    let mut hosts = Hosts(Vec::new());
    for (i, subnet) in subnets.into_iter().enumerate() {
        let ns = format!("mscv-it-{pid}-{i}");
        // interface names have at most 15 bytes
        let tag = format!("{}{i}", pid % 1_000_000);
        let (host_if, peer_if) = (format!("mvh{tag}"), format!("mvn{tag}"));
        let host_addr = format!("10.{subnet}.0.1");
        let peer_addr = format!("10.{subnet}.0.2");
        let out = ip(&["netns", "add", &ns]);
        if !out.status.success() {
            return Err(format!("ip netns add: {}", text(&out).trim()));
        }
        hosts.0.push(Host {
            ns: ns.clone(),
            host_if: host_if.clone(),
            host_addr: host_addr.clone(),
        });
        let out = ip(&[
            "link", "add", &host_if, "type", "veth", "peer", "name", &peer_if,
        ]);
        if !out.status.success() {
            return Err(format!("ip link add veth: {}", text(&out).trim()));
        }
        ip_ok(&["link", "set", &peer_if, "netns", &ns]);
        ip_ok(&["addr", "add", &format!("{host_addr}/24"), "dev", &host_if]);
        ip_ok(&["link", "set", &host_if, "up"]);
        let inside = |args: &[&str]| {
            let mut all = vec!["netns", "exec", &ns, "ip"];
            all.extend_from_slice(args);
            ip_ok(&all);
        };
        inside(&["addr", "add", &format!("{peer_addr}/24"), "dev", &peer_if]);
        inside(&["link", "set", &peer_if, "up"]);
        inside(&["link", "set", "lo", "up"]);
        // 50 Mbit/s each way: a modest cross-host link (an actor sends ~0.3 MB/s)
        let limit = [
            "root", "tbf", "rate", "50mbit", "burst", "64kb", "latency", "50ms",
        ];
        let mut host_side = vec!["qdisc", "add", "dev", &host_if];
        host_side.extend_from_slice(&limit);
        let out = tc(&host_side);
        assert!(out.status.success(), "tc on {host_if}: {}", text(&out));
        // the namespace's side: netem's delay with tbf under it where netem exists, else tbf
        let mut cmd = vec!["netns", "exec", &ns, "tc", "qdisc", "add", "dev", &peer_if];
        if netem_available(&peer_if, &ns) {
            let netem = [
                "netns", "exec", &ns, "tc", "qdisc", "add", "dev", &peer_if, "root", "handle",
                "1:", "netem", "delay", "5ms",
            ];
            ip_ok(&netem);
            cmd.extend_from_slice(&["parent", "1:", "handle", "2:"]);
            cmd.extend_from_slice(&limit[1..]);
            eprintln!("netns: {ns}: netem delay 5ms + tbf 50mbit");
        } else {
            cmd.extend_from_slice(&limit);
            eprintln!("netns: {ns}: tbf 50mbit (netem is not in this kernel)");
        }
        ip_ok(&cmd);
    }
    Ok(hosts)
}

/// An actor in namespace `ns`, sending to replay and following the learner at `host` over
/// gRPC; its stderr in `log`.
fn start_remote_actor(
    ns: &str,
    host: &str,
    ports: (u16, u16),
    actor_id: u32,
    token_file: &Path,
    log: &Path,
) -> Child {
    let (learner_port, replay_port) = ports;
    let stderr = std::fs::File::create(log).expect("actor log");
    Command::new("ip")
        .args(["netns", "exec", ns])
        .arg(binary("actor"))
        .args(["--env", "Hopper-v5", "--transport", "grpc"])
        .args(["--actor-id", &actor_id.to_string()])
        .args(["--seed", &actor_id.to_string()])
        .args(["--num-envs", "2", "--threads", "1", "--segment-len", "100"])
        .args(["--learner-addr", &format!("{host}:{learner_port}")])
        .args(["--replay-addr", &format!("{host}:{replay_port}")])
        .args(["--log-interval-secs", "5"])
        .arg("--token-file")
        .arg(token_file)
        .env_remove("MSCV_TOKEN")
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .expect("ip netns exec actor")
}

/// `key=N` on the actor's "actor stopped" line.
fn stopped_count(log: &Path, key: &str) -> u64 {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let line = text
        .lines()
        .rfind(|l| l.contains("actor stopped"))
        .unwrap_or_else(|| panic!("no 'actor stopped' in {}:\n{}", log.display(), tail(log)));
    line.split_whitespace()
        .find_map(|w| w.strip_prefix(&format!("{key}=")))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no {key}= in {line:?}"))
}

fn wait_child(child: &mut Child, what: &str, timeout: Duration) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(s) = child.try_wait().expect("wait") {
            return s;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what} still running after {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Kills what is still running when the test fails half-way.
struct Procs(Vec<Child>);

impl Drop for Procs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            if c.try_wait().ok().flatten().is_none() {
                terminate(c.id());
            }
        }
        let deadline = Instant::now() + Duration::from_secs(20);
        for c in &mut self.0 {
            while c.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(100));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[test]
fn remote_actors_in_namespaces_survive_a_cut_link_and_replay_loses_nothing() {
    let hosts = match make_hosts(2) {
        Ok(h) => h,
        Err(why) => {
            assert!(
                std::env::var_os("MSCV_REQUIRE_NETNS").is_none(),
                "MSCV_REQUIRE_NETNS is set but namespaces cannot be made: {why}"
            );
            eprintln!("netns: SKIPPED: network namespaces cannot be made here: {why}");
            return;
        }
    };
    let _one = one_cluster_at_a_time();
    let run = run_dir("netns");
    let dir = run.path();
    let (learner_port, replay_port) = (unused_port(), unused_port());
    // runs until stopped: the test ends it once the actors have had their say
    let config = tiny_config("trpo", 100_000, learner_port)
        .replace("replay_port = 0", &format!("replay_port = {replay_port}"))
        .replace("checkpoint_every = 1", "checkpoint_every = 50");
    let learner = start_learner(
        dir,
        &config,
        &["--actors", "1", "--listen", "0.0.0.0", "--token", TOKEN],
    );
    let mut procs = Procs(vec![learner]);
    let rt = runtime();
    let iteration = || learner_iteration(&rt, learner_port).unwrap_or(0);
    wait_until("the first iteration", Duration::from_secs(120), || {
        iteration() >= 1
    });

    let ids = [101u32, 102];
    let logs: Vec<PathBuf> = ids
        .iter()
        .map(|id| dir.join(format!("remote-actor-{id}.log")))
        .collect();
    for (i, h) in hosts.0.iter().enumerate() {
        procs.0.push(start_remote_actor(
            &h.ns,
            &h.host_addr,
            (learner_port, replay_port),
            ids[i],
            // made by the learner for actor ids from 1 on (its own local actor is 0)
            &dir.join("cluster/secrets/remote-actors.token"),
            &logs[i],
        ));
    }
    let counts = || replay_actor_counts(&rt, replay_port);
    wait_until(
        "both remote actors contributing",
        Duration::from_secs(90),
        || {
            let c = counts();
            ids.iter().all(|&id| segments_of(&c, id) > 0)
        },
    );
    let c = counts();
    for &id in &ids {
        let a = c.iter().find(|a| a.id == id).unwrap();
        assert_eq!(a.transport, "grpc", "{a:?}");
    }
    assert!(
        c.iter().any(|a| a.transport == "shm"),
        "the co-located actor: {c:?}"
    );

    // cut the first host off
    let (cut, other) = (ids[0], ids[1]);
    let seen = |c: &[ActorCount], id: u32| {
        c.iter()
            .find(|a| a.id == id)
            .map_or(0, |a| a.segments + a.stale + a.refused + a.echoes)
    };
    let iteration_at_cut = iteration();
    ip_ok(&["link", "set", &hosts.0[0].host_if, "down"]);
    let down_at = Instant::now();
    std::thread::sleep(Duration::from_secs(2));
    // what was in flight when the link went has landed or is stuck; nothing more comes
    let (cut_during, accepted_during, other_during) = {
        let c = counts();
        (seen(&c, cut), segments_of(&c, cut), segments_of(&c, other))
    };
    std::thread::sleep(LINK_DOWN.saturating_sub(down_at.elapsed()));
    let c = counts();
    let iteration_at_up = iteration();
    assert_eq!(
        seen(&c, cut),
        cut_during,
        "segments from a host whose link is down"
    );
    assert!(
        segments_of(&c, other) > other_during,
        "the other remote actor stopped contributing while the first was cut off: {c:?}"
    );
    assert!(
        iteration_at_up > iteration_at_cut,
        "training stopped while one host was cut off (iteration {iteration_at_cut})"
    );
    ip_ok(&["link", "set", &hosts.0[0].host_if, "up"]);
    let up_at = Instant::now();
    // back: first its queue (acted during the cut, refused as stale where the learner moved on
    // by more than the staleness bound), then segments of the policy it hears of once more
    wait_until(
        "the cut-off actor reaching replay again",
        Duration::from_secs(60),
        || seen(&counts(), cut) > cut_during,
    );
    let reconnect = up_at.elapsed();
    wait_until(
        "the cut-off actor contributing again",
        Duration::from_secs(60),
        || segments_of(&counts(), cut) > accepted_during,
    );
    let contributes = up_at.elapsed();
    eprintln!(
        "netns: link down {:.1} s; training went {iteration_at_cut} -> {iteration_at_up} meanwhile; \
         the cut-off actor's segments reached replay again {:.2} s after the link came back, \
         and were accepted again after {:.2} s",
        (up_at - down_at).as_secs_f64(),
        reconnect.as_secs_f64(),
        contributes.as_secs_f64()
    );
    assert!(
        reconnect <= RECONNECT_GOAL,
        "the cut-off actor took {reconnect:?} to reach replay again (goal {RECONNECT_GOAL:?})"
    );
    // replay's stale refusals make the actor re-dial its stalled WatchPolicy stream at once
    // instead of waiting for TCP to notice
    assert!(
        contributes <= RECONNECT_GOAL,
        "the cut-off actor took {contributes:?} to be accepted again (goal {RECONNECT_GOAL:?})"
    );
    // a little more training with both, then the remote actors stop and flush
    let more = iteration() + 2;
    wait_until("two more iterations", Duration::from_secs(120), || {
        iteration() >= more
    });
    for (i, &id) in ids.iter().enumerate() {
        let child = &mut procs.0[1 + i];
        terminate(child.id());
        let status = wait_child(
            child,
            &format!("remote actor {id}"),
            Duration::from_secs(30),
        );
        assert!(status.success(), "actor {id}: {status}: {}", tail(&logs[i]));
    }
    let c = counts();
    for (i, &id) in ids.iter().enumerate() {
        let log = std::fs::read_to_string(&logs[i]).unwrap();
        assert!(
            !log.contains("segments not delivered"),
            "actor {id} lost segments:\n{}",
            tail(&logs[i])
        );
        let a = c.iter().find(|a| a.id == id).expect("counted");
        let (segments, steps) = (
            stopped_count(&logs[i], "segments"),
            stopped_count(&logs[i], "steps"),
        );
        eprintln!(
            "netns: actor {id}: made {segments} segments / {steps} steps; replay accepted {} / {} \
             steps, refused {} as stale (acted by a policy over the staleness bound) and {} for \
             other reasons, and dropped {} echoes of retried calls",
            a.segments, a.steps, a.stale, a.refused, a.echoes
        );
        assert_eq!(
            a.segments + a.stale + a.refused,
            segments,
            "actor {id}: replay's accepted + refused against the segments the actor made \
             (less: lost on the way; more: stored twice): {a:?}"
        );
        assert_eq!(a.refused, 0, "actor {id}: {a:?}");
        assert!(a.steps <= steps, "actor {id}: {a:?}, made {steps} steps");
    }
    assert_eq!(
        replay_lost_segments(&rt, replay_port),
        Some(0),
        "replay saw sequence gaps"
    );
    let mut learner = procs.0.remove(0);
    terminate(learner.id());
    let status = wait_exit(&mut learner, dir, Duration::from_secs(60));
    assert!(
        status.success(),
        "{status}: {}",
        tail(&dir.join("learner.stderr"))
    );
    drop(procs);
    drop(hosts);
}

//! A cluster run that really crosses a network: the learner in one network namespace, two
//! actor "hosts" in two others, joined by veth pairs on a bridge in a private /24 that exists only
//! inside this test, over TLS with client certificates made at test time by
//! `deploy/cluster/make-certs.sh`, every process started through the entry points
//! `deploy/cluster/learner.sh` and `deploy/cluster/actor.sh` (host A runs its host router and two
//! actors, host B its router and one actor).
//!
//! It checks: training proceeds and the weights reach every actor; a session without a client
//! certificate cannot connect; a valid certificate of a common name outside the access list connects
//! but can neither put rollouts (the learner's rejection counters do not move, while the same garbage
//! from a listed certificate is counted) nor read the weights (no reply, no broadcast); host A's router,
//! from host A's namespace, admits neither a plain TCP client nor a TLS client without a certificate,
//! lets a stranger's certificate do nothing, and lets even the host's own certificate neither pause the
//! host's actors (forged pause heartbeats of the current epoch leave them training) nor feed them
//! weights nor read rollouts (`host_router_checks`); with the per-host
//! router the learner sends each weights version once to a host of two actors (veth byte counters);
//! a host whose link is cut for [`CUT_S`] seconds (the issue's 30 s: it outlasts Zenoh's 10 s lease, so
//! the sessions really expire) reconnects by itself and its rollouts are accepted again within
//! [`RECONNECT_S`] seconds of the link coming back (the issue's 10 s; about 2 s measured, see the comment
//! at the check).
//!
//! Without the right to make namespaces (not root) it says so loudly and runs the TLS and access checks
//! over loopback instead; it never passes silently. The probe sessions are this test binary itself,
//! run again inside a namespace with `--ignored --exact probe_session` and a JSON spec in `OMT_PROBE`.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::future::IntoFuture;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use omt_tests::process::{exit_within, free_port, lines, output_within, signal, wait_until};
use serde_json::{json, Value};

const RUN: &str = "netns-test";
/// The private /24 of the test's network (inside its namespaces only).
const SUBNET: &str = "10.213.77";
/// What the probes put (not an omt message).
const GARBAGE: &[u8] = b"probe: not a rollout";
/// How long host A's link is cut, in seconds.
const CUT_S: u64 = 30;
/// How long after the link comes back host A's rollouts must be accepted again, in seconds.
const RECONNECT_S: u64 = 10;
/// Host 0's certificate as a client session (the Zenoh config of host 0's actors, under make-certs.sh's
/// tree); the router's own file adds a listener and the router's access control.
const HOST0_CLIENT: &str = "host-0/host-0-actors-zenoh.json5";

/// Runs `cmd` (at most two minutes); its stdout, or its stderr as the error when it fails.
fn run(cmd: &mut Command) -> Result<String, String> {
    let what = format!("{cmd:?}");
    let out = output_within(cmd, 120, &what);
    if !out.status.success() {
        return Err(format!("{cmd:?}: {}", String::from_utf8_lossy(&out.stderr).trim()));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

fn ip(args: &[&str]) -> Result<String, String> {
    run(Command::new("ip").args(args))
}

/// The test's namespaces: `l` (learner), `a` and `b` (actor hosts), `s` (the switch: a bridge that the
/// three veth pairs plug into). Dropping it deletes them, on failure too.
struct Net {
    l: String,
    a: String,
    b: String,
    s: String,
    made: Vec<String>,
}

impl Net {
    fn create() -> Result<Net, String> {
        let path = std::env::var_os("PATH").unwrap_or_default();
        if !std::env::split_paths(&path).any(|dir| dir.join("ip").is_file()) {
            return Err("no `ip` command (iproute2) on the PATH".into());
        }
        let tag = std::process::id() % 100_000;
        let name = |r: &str| format!("omt{r}{tag}");
        let mut net = Net { l: name("l"), a: name("a"), b: name("b"), s: name("s"), made: Vec::new() };
        for ns in [net.s.clone(), net.l.clone(), net.a.clone(), net.b.clone()] {
            ip(&["netns", "add", ns.as_str()])?;
            net.made.push(ns.clone());
            ip(&["-n", ns.as_str(), "link", "set", "lo", "up"])?;
        }
        let s = net.s.clone();
        let s = s.as_str();
        ip(&["-n", s, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", s, "link", "set", "br0", "up"])?;
        for (host, port, last) in
            [(net.l.as_str(), "pl", 1), (net.a.as_str(), "pa", 2), (net.b.as_str(), "pb", 3)]
        {
            ip(&["-n", s, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", host])?;
            ip(&["-n", s, "link", "set", port, "master", "br0"])?;
            ip(&["-n", s, "link", "set", port, "up"])?;
            ip(&["-n", host, "addr", "add", &format!("{SUBNET}.{last}/24"), "dev", "eth0"])?;
            ip(&["-n", host, "link", "set", "eth0", "up"])?;
        }
        // The bridge forwards as soon as its ports are up (no STP); check the path before going on: a
        // refused TCP connection to the learner's namespace (nothing listens yet) proves it is reachable.
        let deadline = Instant::now() + Duration::from_secs(10);
        let knock = format!("echo > /dev/tcp/{SUBNET}.1/9");
        loop {
            let e = ip(&["netns", "exec", net.a.as_str(), "timeout", "2", "bash", "-c", knock.as_str()])
                .unwrap_err();
            if e.contains("refused") {
                break;
            }
            if Instant::now() > deadline {
                return Err(format!("host A cannot reach the learner's namespace over the test bridge: {e}"));
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        Ok(net)
    }

    /// Bytes counter `what` (`rx_bytes` or `tx_bytes`) of `ns`'s eth0.
    fn bytes(&self, ns: &str, what: &str) -> u64 {
        let path = format!("/sys/class/net/eth0/statistics/{what}");
        let text = ip(&["netns", "exec", ns, "cat", path.as_str()]).unwrap();
        text.trim().parse().unwrap()
    }

    /// Sets the switch's port of host A up or down (host A's cable).
    fn link_a(&self, up: bool) {
        ip(&["-n", self.s.as_str(), "link", "set", "pa", if up { "up" } else { "down" }]).unwrap();
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for ns in self.made.iter().rev() {
            if let Err(e) = ip(&["netns", "del", ns.as_str()]) {
                eprintln!("cluster test: cleaning up namespace {ns}: {e}");
            }
        }
    }
}

/// Processes started in their own process groups (the entry-point scripts start children); dropping
/// it stops every group: SIGTERM, then SIGKILL for what is left.
struct Procs(Vec<(String, Child)>);

impl Procs {
    /// Starts `program args` (inside namespace `ns` when given), stderr into `log`.
    fn start(&mut self, name: &str, ns: Option<&str>, program: &Path, args: &[String], log: &Path) {
        let mut cmd = match ns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(program);
                c
            }
            None => Command::new(program),
        };
        let bin = omt_tests::bin("omt-learner");
        cmd.args(args)
            .env("OMT_BIN", bin.parent().unwrap())
            .env("RUST_LOG", std::env::var("OMT_CLUSTER_RUST_LOG").unwrap_or_else(|_| "info".into()))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log).unwrap())
            .process_group(0);
        let child = cmd.spawn().unwrap_or_else(|e| panic!("starting {name}: {e}"));
        self.0.push((name.to_owned(), child));
    }

    /// Stops process group `name` (SIGTERM, up to 20 s for a clean exit, then SIGKILL).
    fn stop(&mut self, name: &str) {
        let Some(i) = self.0.iter().position(|(n, _)| n == name) else { return };
        let (_, mut child) = self.0.remove(i);
        stop_group(&mut child);
    }
}

/// Stops `child`'s process group: SIGTERM, up to 20 s for the leader to exit (then it is killed), SIGKILL
/// for what is left of the group. Never panics: it runs in `Drop`, during a failed test too.
fn stop_group(child: &mut Child) {
    signal_group(child.id(), "TERM");
    let _ = exit_within(child, 20);
    signal_group(child.id(), "KILL");
}

/// Sends `signal` to process group `group` (through `kill`, under a deadline; a failure is ignored).
fn signal_group(group: u32, signal: &str) {
    let group = format!("-{group}");
    // Quiet: the group is often gone already by the SIGKILL that follows a clean exit.
    let mut kill = Command::new("kill");
    kill.args([&format!("-{signal}"), "--", &group]).stderr(Stdio::null());
    if let Ok(mut kill) = kill.spawn() {
        let _ = exit_within(&mut kill, 10);
    }
}

impl Drop for Procs {
    fn drop(&mut self) {
        for (_, child) in &mut self.0 {
            stop_group(child);
        }
    }
}

/// The pid of the running `omt-actor` of actor id `id` (not a host router), if there is one.
fn actor_pid_opt(id: u32) -> Option<u32> {
    let want = format!("--actor-id {id} ");
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let cmd = std::fs::read(e.path().join("cmdline")).ok()?;
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        (cmd.contains("omt-actor ") && cmd.contains(&want) && !cmd.contains("--host-router")).then_some(pid)
    })
}

fn actor_pid(id: u32) -> u32 {
    actor_pid_opt(id).unwrap_or_else(|| panic!("no omt-actor process of actor {id}"))
}

fn read_log(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn script(name: &str) -> PathBuf {
    repo().join("deploy/cluster").join(name)
}

fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| s.to_string()).collect()
}

/// The learner's last whole line of updates.jsonl so far.
fn last_update(run_dir: &Path) -> Option<Value> {
    lines(&run_dir.join("updates.jsonl")).pop()
}

fn rejected(u: &Value) -> u64 {
    u["counters"]["rejected"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum()
}

/// Waits up to `secs` for an update line for which `check` holds; fails naming `what` (a
/// [`LogsOnFailure`] then shows the last update and the logs).
fn wait_update(run_dir: &Path, secs: u64, what: &str, check: impl Fn(&Value) -> bool) -> Value {
    wait_until(secs, what, || last_update(run_dir).filter(|u| check(u)))
}

/// Prints the learner's last update and the tails of the processes' logs when the test fails (dropped
/// during a panic), after the processes stopped; copies the logs to `OMT_CLUSTER_KEEP_LOGS` when set.
struct LogsOnFailure {
    logs: PathBuf,
    run_dir: PathBuf,
}

impl Drop for LogsOnFailure {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let last = last_update(&self.run_dir).map(|u| {
                json!({"frames": u["frames"], "actors_active": u["actors_active"],
                       "weights_version": u["weights_version"], "counters": u["counters"]})
            });
            eprintln!(
                "cluster test failed; last update {last:?}; the processes' logs end with:\n{}",
                tail_logs(&self.logs)
            );
        }
        // OMT_CLUSTER_KEEP_LOGS=DIR keeps the processes' logs (with OMT_CLUSTER_RUST_LOG, for example
        // `info,zenoh_transport=debug`, to trace the reconnection), passed or failed.
        if let Ok(keep) = std::env::var("OMT_CLUSTER_KEEP_LOGS") {
            let mut cp = Command::new("cp");
            cp.args(["-r", &self.logs.display().to_string(), &keep]);
            if let Ok(mut cp) = cp.spawn() {
                let _ = exit_within(&mut cp, 60);
            }
        }
    }
}

fn tail_logs(dir: &Path) -> String {
    let mut out = String::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        if entry.path().extension().is_some_and(|e| e == "log") {
            let text = std::fs::read_to_string(entry.path()).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(30).collect();
            out += &format!("--- {}\n", entry.path().display());
            for l in tail.iter().rev() {
                out += &format!("{l}\n");
            }
        }
    }
    out
}

/// What a probe session saw.
#[derive(Debug)]
struct Probe {
    /// Routers the session was connected to after opening.
    routers: u64,
    /// Replies to the weights query, and the bytes of the first.
    replies: u64,
    reply_bytes: u64,
    /// Weight broadcasts received while subscribed.
    samples: u64,
    /// Rollouts (of any actor) received while subscribed.
    rollouts: u64,
}

/// What a probe does besides its puts: forge the learner's pause heartbeats (of the learner's current
/// `epoch`, valid messages that an actor would obey) for `ms` milliseconds.
struct Forge {
    epoch: u64,
    ms: u64,
}

/// Runs a probe session (this test binary) in `ns` (or here): connects to `connect` with Zenoh config
/// `file`, puts garbage `puts` on each of `put_keys`, queries the latest weights and listens to the
/// weights and rollout broadcasts for `listen_ms`.
fn probe(ns: Option<&str>, connect: &str, file: &Path, put_keys: &[(String, u64)], listen_ms: u64) -> Probe {
    probe_forging(ns, connect, file, put_keys, listen_ms, None)
}

/// [`probe`], forging the learner's pause heartbeats first when `forge` is given.
fn probe_forging(
    ns: Option<&str>,
    connect: &str,
    file: &Path,
    put_keys: &[(String, u64)],
    listen_ms: u64,
    forge: Option<Forge>,
) -> Probe {
    let (pause_epoch, pause_ms) = forge.map_or((0, 0), |f| (f.epoch, f.ms));
    let spec = json!({
        "connect": connect, "file": file, "puts": put_keys, "listen_ms": listen_ms,
        "query": format!("omt/{RUN}/weights/latest"), "sub": format!("omt/{RUN}/weights"),
        "rollouts": format!("omt/{RUN}/rollout/*"), "heartbeat": format!("omt/{RUN}/heartbeat"),
        "pause_epoch": pause_epoch, "pause_ms": pause_ms,
    });
    let exe = std::env::current_exe().unwrap();
    let mut cmd = match ns {
        Some(ns) => {
            let mut c = Command::new("ip");
            c.args(["netns", "exec", ns]).arg(&exe);
            c
        }
        None => Command::new(&exe),
    };
    cmd.args(["probe_session", "--exact", "--ignored", "--nocapture", "--test-threads", "1"])
        .env("OMT_PROBE", spec.to_string())
        .env("RUST_LOG", "warn");
    let out = run(&mut cmd).unwrap_or_else(|e| panic!("probe failed: {e}"));
    let line = out
        .lines()
        .find_map(|l| l.split("PROBE_RESULT ").nth(1))
        .unwrap_or_else(|| panic!("probe printed no result:\n{out}"));
    let v: Value = serde_json::from_str(line).unwrap();
    let n = |k: &str| v[k].as_u64().unwrap();
    Probe {
        routers: n("routers"),
        replies: n("replies"),
        reply_bytes: n("reply_bytes"),
        samples: n("samples"),
        rollouts: n("rollouts"),
    }
}

/// A Zenoh client session for the cluster test's checks, run by [`probe`] as a child process (inside a
/// network namespace). Does nothing in a normal test run.
#[test]
#[ignore = "a probe session that the cluster test runs as a child process inside a network namespace"]
fn probe_session() {
    let Ok(spec) = std::env::var("OMT_PROBE") else { return };
    let spec: Value = serde_json::from_str(&spec).unwrap();
    let mut z = omt_common::config::ZenohConfig { connect_timeout_ms: 3000, ..Default::default() };
    z.actor.connect = vec![spec["connect"].as_str().unwrap().to_owned()];
    z.actor.config_file = spec["file"].as_str().unwrap().into();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let result = rt.block_on(async {
        let t = |s| Duration::from_secs(s);
        let session = match tokio::time::timeout(t(20), omt_actor::net::open_session(&z)).await {
            Ok(Ok(s)) => s,
            Ok(Err(e)) => {
                eprintln!("probe: open failed: {e}");
                return json!({"routers": 0, "replies": 0, "reply_bytes": 0, "samples": 0, "rollouts": 0});
            }
            Err(_) => panic!("probe: open timed out"),
        };
        tokio::time::sleep(t(1)).await;
        let routers = session.info().routers_zid().await.count();
        let sub = session.declare_subscriber(spec["sub"].as_str().unwrap()).await.unwrap();
        let rollouts = session.declare_subscriber(spec["rollouts"].as_str().unwrap()).await.unwrap();
        forge_pauses(&session, &spec).await;
        for put in spec["puts"].as_array().unwrap() {
            let key = put[0].as_str().unwrap();
            for _ in 0..put[1].as_u64().unwrap() {
                let _ = tokio::time::timeout(t(5), session.put(key, GARBAGE.to_vec()).into_future()).await;
            }
        }
        let (mut replies, mut reply_bytes) = (0, 0);
        if let Ok(Ok(rx)) = tokio::time::timeout(
            t(5),
            session.get(spec["query"].as_str().unwrap()).timeout(t(8)).into_future(),
        )
        .await
        {
            while let Ok(Ok(reply)) = tokio::time::timeout(t(10), rx.recv_async()).await {
                if let Ok(sample) = reply.result() {
                    replies += 1;
                    if reply_bytes == 0 {
                        reply_bytes = sample.payload().len();
                    }
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(spec["listen_ms"].as_u64().unwrap())).await;
        // The probe's own puts on the weights key come back to its own subscriber: not counted.
        let mut samples = 0;
        while let Ok(Some(sample)) = sub.try_recv() {
            if sample.payload().to_bytes().as_ref() != GARBAGE {
                samples += 1;
            }
        }
        let mut read_rollouts = 0;
        while let Ok(Some(sample)) = rollouts.try_recv() {
            if sample.payload().to_bytes().as_ref() != GARBAGE {
                read_rollouts += 1;
            }
        }
        let _ = tokio::time::timeout(t(5), session.close().into_future()).await;
        json!({"routers": routers, "replies": replies, "reply_bytes": reply_bytes, "samples": samples,
               "rollouts": read_rollouts})
    });
    println!("PROBE_RESULT {result}");
}

/// Puts the learner's heartbeat with the pause flag every 50 ms for `pause_ms` of the probe's spec: a
/// valid message of the learner's current epoch, which every actor running its weights would obey.
async fn forge_pauses(session: &zenoh::Session, spec: &Value) {
    let ms = spec["pause_ms"].as_u64().unwrap();
    if ms == 0 {
        return;
    }
    let codec = omt_common::wire::Codec::new(RUN, omt_common::wire::Limits::default()).unwrap();
    let beat = omt_common::wire::Stats {
        sender: omt_common::wire::Sender::Learner,
        epoch: spec["pause_epoch"].as_u64().unwrap(),
        policy_version: 0,
        frames: 0,
        episodes: 0,
        rollouts: 0,
        lost: 0,
        process: spec["pause_epoch"].as_u64().unwrap(),
        uptime_s: 1.0,
        backlog: 0,
        pause: true,
    };
    let bytes = codec.encode(&beat).unwrap();
    let key = spec["heartbeat"].as_str().unwrap();
    let end = Instant::now() + Duration::from_millis(ms);
    while Instant::now() < end {
        let _ =
            tokio::time::timeout(Duration::from_secs(1), session.put(key, bytes.clone()).into_future()).await;
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Writes the run's config: the tiny room, fast weights, a frame budget the test never reaches.
fn write_config(dir: &Path, rooms: &Path) -> PathBuf {
    let path = dir.join("cluster.toml");
    let text = format!(
        "preset = \"quick\"\n[run]\nid = \"{RUN}\"\ndir = {runs:?}\n\
         [env]\ndataset_dir = {rooms:?}\nrooms = [\"FloorPlan401\"]\n\
         [learner]\ncheckpoint_every_updates = 100000\npublish_interval_ms = 200\n\
         [actor]\nenvs = 1\nnice = 0\n[zenoh]\nconnect_timeout_ms = 3000\n",
        runs = dir.join("runs").display().to_string(),
        rooms = rooms.display().to_string(),
    );
    std::fs::write(&path, text).unwrap();
    path
}

fn make_certs(dir: &Path, learner_host: &str) -> PathBuf {
    let certs = dir.join("certs");
    let out = output_within(
        Command::new("bash")
            .arg(script("make-certs.sh"))
            .args(["--out", certs.to_str().unwrap(), "--learner-host", learner_host, "--run", RUN])
            .args(["--actors", "3", "--host", "0:0-1", "--host", "1:2", "--client", "omt-stranger"]),
        120,
        "make-certs.sh",
    );
    assert!(out.status.success(), "make-certs.sh failed:\n{}", String::from_utf8_lossy(&out.stderr));
    // A session that trusts the CA but has no certificate of its own.
    let ca = certs.join("ca/ca.pem");
    let nocert = format!("{{ transport: {{ link: {{ tls: {{ root_ca_certificate: {ca:?}, verify_name_on_connect: true }} }} }} }}");
    std::fs::write(certs.join("nocert-zenoh.json5"), nocert).unwrap();
    certs
}

/// The number at the start of `s` (after spaces).
fn leading_u64(s: &str) -> Option<u64> {
    let s = s.trim_start();
    let end = s.find(|c: char| !c.is_ascii_digit()).unwrap_or(s.len());
    s[..end].parse().ok()
}

/// Weight payloads each actor of a log refused (its closing line).
fn actor_weights_rejected(log: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    text.lines()
        .filter(|l| l.contains("stopping after"))
        .filter_map(|l| l.split(" weight payloads rejected").next()?.rsplit(' ').next()?.parse().ok())
        .collect()
}

/// The first and the last weights version an actor's log reports.
fn actor_versions(log: &Path) -> Vec<(u64, u64)> {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let mut firsts = Vec::new();
    let mut lasts = Vec::new();
    for line in text.lines() {
        if let Some(rest) = line.split("weights epoch ").nth(1) {
            if let Some(v) = rest.split("version ").nth(1).and_then(leading_u64) {
                firsts.push(v);
            }
        }
        if line.contains("stopping after") {
            if let Some(v) = line.split("weights version ").nth(1).and_then(leading_u64) {
                lasts.push(v);
            }
        }
    }
    firsts.into_iter().zip(lasts).collect()
}

/// The access checks of the router at `connect` (the learner, or host 0's router), from namespace `ns`
/// (or here): no certificate, a stranger's, and host 0's certificate through Zenoh config `control` as
/// the control that shows the counters would have seen a put. Nobody reads rollouts.
fn access_checks(ns: Option<&str>, connect: &str, certs: &Path, run_dir: &Path, control: &str) -> u64 {
    let nocert = probe(ns, connect, &certs.join("nocert-zenoh.json5"), &[], 1500);
    eprintln!("cluster test: {connect}: no client certificate: {nocert:?}");
    assert_eq!(
        (nocert.routers, nocert.replies, nocert.samples, nocert.rollouts),
        (0, 0, 0, 0),
        "a session without a client certificate connected to {connect}"
    );

    let before = rejected(&last_update(run_dir).unwrap());
    let rollout = |id: u32| format!("omt/{RUN}/rollout/{id}");
    let weights = format!("omt/{RUN}/weights");
    let stranger = probe(
        ns,
        connect,
        &certs.join("client-omt-stranger/client-omt-stranger-zenoh.json5"),
        &[(rollout(0), 5), (weights.clone(), 2), (format!("omt/{RUN}/heartbeat"), 2)],
        2500,
    );
    eprintln!("cluster test: {connect}: valid certificate, common name not listed: {stranger:?}");
    assert!(
        stranger.routers >= 1,
        "the stranger's certificate is valid: its TLS session must open ({stranger:?})"
    );
    assert_eq!((stranger.replies, stranger.samples), (0, 0), "a stranger read the weights");
    assert_eq!(stranger.rollouts, 0, "a stranger read rollouts");
    std::thread::sleep(Duration::from_secs(3));
    let after = rejected(&last_update(run_dir).unwrap());
    assert_eq!(after, before, "the stranger's rollout puts reached the learner");

    // The control: host 0's certificate may put on rollout/0 (counted as garbage), not on host 1's
    // rollout/2, and reads the weights.
    let control =
        probe(ns, connect, &certs.join(control), &[(rollout(0), 1), (rollout(2), 3), (weights, 2)], 2500);
    eprintln!("cluster test: {connect}: host 0's certificate: {control:?}");
    assert!(
        control.replies >= 1 && control.samples >= 1,
        "a listed certificate must read the weights: {control:?}"
    );
    assert_eq!(control.rollouts, 0, "host 0's certificate read rollouts");
    let counted = wait_update(run_dir, 15, "the control's garbage rollout counted", |u| rejected(u) > after);
    std::thread::sleep(Duration::from_secs(2));
    let counted = rejected(&last_update(run_dir).unwrap_or(counted));
    assert_eq!(counted - after, 1, "host 0's put on its own key is received, the one on host 1's key is not");
    control.reply_bytes
}

#[test]
fn a_cluster_over_network_namespaces() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401");
    let config = write_config(tmp.path(), &rooms);
    let config_s = config.display().to_string();
    let run_dir = tmp.path().join("run");
    let logs = tmp.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let log = |name: &str| logs.join(format!("{name}.log"));

    // OMT_CLUSTER_TEST_LOOPBACK=1 takes the path of a machine without namespaces (to test it as root).
    let forced = std::env::var("OMT_CLUSTER_TEST_LOOPBACK").is_ok_and(|v| v == "1");
    let net = match if forced { Err("OMT_CLUSTER_TEST_LOOPBACK=1".to_owned()) } else { Net::create() } {
        Ok(net) => net,
        Err(why) => {
            eprintln!(
                "\n*** cluster test: CANNOT MAKE NETWORK NAMESPACES ({why}).\n*** Not root? The link cut and the \
                 per-host egress checks are SKIPPED; the TLS and access-control checks run over loopback.\n"
            );
            return loopback_checks(tmp.path(), &config_s, &run_dir, &logs);
        }
    };
    // Declared after the namespaces, so that a failure stops the processes (and prints their logs)
    // before the namespaces go.
    let _logs_on_failure = LogsOnFailure { logs: logs.clone(), run_dir: run_dir.clone() };
    let mut procs = Procs(Vec::new());
    let certs = make_certs(tmp.path(), &format!("{SUBNET}.1"));
    let learner = format!("tls/{SUBNET}.1:7447");

    // Each holder gets its own folder of make-certs.sh's tree (the documented layout: no ca.key, no other
    // holder's key).
    let folder = |name: &str| certs.join(name).display().to_string();
    let learner_args = strings(&[
        "--config",
        &config_s,
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--certs",
        &folder("learner"),
    ]);
    let learner_args =
        [learner_args, strings(&["--listen", &learner, "--", "--max-seconds", "420"])].concat();
    procs.start("learner", Some(net.l.as_str()), &script("learner.sh"), &learner_args, &log("learner"));
    let host = |index: &str, actors: &str, first: &str| {
        strings(&["--config", &config_s, "--connect", &learner, "--certs", &folder(&format!("host-{index}"))])
            .into_iter()
            .chain(strings(&["--host-router", "--index", index, "--actors", actors, "--first-id", first]))
            .collect::<Vec<_>>()
    };
    // Host A: router + actors 0 and 1; host B: router + actor 2 (index 1, first id 1 + 1).
    procs.start("host-a", Some(net.a.as_str()), &script("actor.sh"), &host("0", "2", "0"), &log("host-a"));
    procs.start("host-b", Some(net.b.as_str()), &script("actor.sh"), &host("1", "1", "1"), &log("host-b"));
    let started = wait_update(&run_dir, 90, "rollouts of all 3 actors trained on", |u| {
        u["actors_active"].as_u64() == Some(3)
    });
    eprintln!("cluster test: all 3 actors active at {} frames", started["frames"]);

    // Access control and certificates, from host A's namespace: the learner's, then host A's router's.
    let weight_bytes = access_checks(Some(net.a.as_str()), &learner, &certs, &run_dir, HOST0_CLIENT);
    host_router_checks(net.a.as_str(), &certs, &run_dir);

    // Weights traffic: one copy per host with the host routers (host A has two actors).
    let versions = |u: &Value| u["counters"]["weights_published"].as_u64().unwrap();
    let u0 = last_update(&run_dir).unwrap();
    let (l0, a0, b0) =
        (net.bytes(&net.l, "tx_bytes"), net.bytes(&net.a, "rx_bytes"), net.bytes(&net.b, "rx_bytes"));
    std::thread::sleep(Duration::from_secs(8));
    let u1 = last_update(&run_dir).unwrap();
    let (l1, a1, b1) =
        (net.bytes(&net.l, "tx_bytes"), net.bytes(&net.a, "rx_bytes"), net.bytes(&net.b, "rx_bytes"));
    let published = versions(&u1) - versions(&u0);
    assert!(published >= 3, "too few weights versions to judge: {published}");
    let per = |bytes: u64| bytes as f64 / published as f64 / weight_bytes as f64;
    let (per_l, per_a, per_b) = (per(l1 - l0), per(a1 - a0), per(b1 - b0));
    eprintln!(
        "cluster test: {published} weights versions of {weight_bytes} bytes: per version the learner sent \
         {per_l:.2} copies, host A (2 actors) received {per_a:.2}, host B (1 actor) {per_b:.2}"
    );
    assert!(per_a < 1.5, "host A's router should receive one copy per version, got {per_a:.2}");
    assert!(per_l < 2.6, "the learner should send one copy per host (2), got {per_l:.2}");

    // Cut host A's link: only host B's actor stays active; after the cut A reconnects by itself.
    net.link_a(false);
    let cut = Instant::now();
    wait_update(&run_dir, CUT_S + 10, "host A's actors inactive during the cut", |u| {
        u["actors_active"].as_u64() == Some(1)
    });
    let cut_rx = net.bytes(&net.a, "rx_bytes");
    std::thread::sleep(Duration::from_secs(CUT_S).saturating_sub(cut.elapsed()));
    assert_eq!(net.bytes(&net.a, "rx_bytes"), cut_rx, "host A received traffic during the cut");
    let at_up = last_update(&run_dir).unwrap()["update"].as_u64().unwrap();
    net.link_a(true);
    let up = Instant::now();
    // The issue asks for 10 s. Before the vendored zenoh-link-tls bounded its close (1 s per step, then an
    // abortive SO_LINGER 0), 13-25 s: closing the dead link blocked a runtime thread in a 10 s linger
    // and the peer's new link waited for the old transport to go (docs/cluster.md); since, about 2 s.
    wait_update(&run_dir, RECONNECT_S, "host A's rollouts accepted again after the link came back", |u| {
        u["update"].as_u64() > Some(at_up) && u["actors_active"].as_u64() == Some(3)
    });
    eprintln!(
        "cluster test: host A's rollouts accepted again {:.1} s after the link came back",
        up.elapsed().as_secs_f64()
    );

    // A crashed actor is restarted where it runs (actor.sh's supervision) and rejoins: kill -9 actor 2
    // of host B; more than 5 s later (the window of `actors_active`) all 3 actors are active again.
    let victim = actor_pid(2);
    let at_kill = last_update(&run_dir).unwrap()["update"].as_u64().unwrap();
    signal(victim, "KILL");
    let killed = Instant::now();
    wait_until(30, "actor 2 restarted by actor.sh", || actor_pid_opt(2).filter(|&p| p != victim));
    std::thread::sleep(Duration::from_secs(6).saturating_sub(killed.elapsed()));
    wait_update(&run_dir, 90, "the restarted actor 2's rollouts trained on", |u| {
        u["update"].as_u64() > Some(at_kill) && u["actors_active"].as_u64() == Some(3)
    });
    eprintln!(
        "cluster test: actor 2 killed, restarted and active again after {:.1} s",
        killed.elapsed().as_secs_f64()
    );
    assert!(read_log(&log("host-b")).contains("actor 2 exited"), "actor.sh did not report the crash");

    let end = last_update(&run_dir).unwrap();
    assert!(end["frames"].as_u64() > started["frames"].as_u64(), "training did not proceed");
    procs.stop("host-a");
    procs.stop("host-b");
    procs.stop("learner");
    for host in ["host-a", "host-b"] {
        let versions = actor_versions(&log(host));
        eprintln!("cluster test: {host}: actors' first and last weights versions {versions:?}");
        assert!(
            !versions.is_empty() && versions.iter().all(|(first, last)| last > first),
            "{host}: weights did not reach every actor: {versions:?}\n{}",
            tail_logs(&logs)
        );
        // The probes' garbage on the weights key never reached an actor.
        let refused = actor_weights_rejected(&log(host));
        assert!(
            !refused.is_empty() && refused.iter().all(|&n| n == 0),
            "{host}: forged weights reached an actor: {refused:?}"
        );
    }
    let rejections = rejected(&end);
    assert_eq!(rejections, 2, "only the controls' garbage rollouts are rejected: {}", end["counters"]);
    drop(net);
}

/// Host A's router (`actor.sh --host-router --certs`) as seen by another user of host A, from its
/// namespace: a plain TCP client and a TLS client without a certificate cannot connect to its loopback
/// listener; a stranger's certificate connects but can neither read the weights or rollouts nor put a
/// rollout the learner receives ([`access_checks`]); and even the host's own certificate cannot pause the
/// host's actors: 24 s of valid pause heartbeats of the learner's current epoch, forged with it through
/// the router, leave both actors of host A training (an obeyed pause would silence them within 1 s, and
/// the learner counts an actor active only if it sent a rollout in the last 5 s). The forged weights of
/// the probes are checked at the end of the test (no actor of host A rejected a weights payload).
fn host_router_checks(ns: &str, certs: &Path, run_dir: &Path) {
    let router = "tls/127.0.0.1:7448";
    let plain = probe(Some(ns), "tcp/127.0.0.1:7448", Path::new(""), &[], 1500);
    eprintln!("cluster test: plain TCP client of host A's router: {plain:?}");
    assert_eq!(
        (plain.routers, plain.replies, plain.samples, plain.rollouts),
        (0, 0, 0, 0),
        "a plain TCP client reached host A's router"
    );
    access_checks(Some(ns), router, certs, run_dir, HOST0_CLIENT);

    let epoch: u64 = std::fs::read_to_string(run_dir.join("epoch")).unwrap().trim().parse().unwrap();
    let at = last_update(run_dir).unwrap()["update"].as_u64().unwrap();
    let (file, ns_name) = (certs.join(HOST0_CLIENT), ns.to_owned());
    let forger = std::thread::spawn(move || {
        probe_forging(Some(ns_name.as_str()), router, &file, &[], 500, Some(Forge { epoch, ms: 24_000 }))
    });
    std::thread::sleep(Duration::from_secs(14));
    // An update made after 14 s of forged pauses (an obeyed pause would have stopped host A's rollouts,
    // and with them its actors' count, within the 5 s window).
    let mid = last_update(run_dir).unwrap()["update"].as_u64().unwrap().max(at);
    let during = wait_update(run_dir, 10, "host A's actors training while pauses are forged", |u| {
        u["update"].as_u64() > Some(mid) && u["actors_active"].as_u64() == Some(3)
    });
    let forged = forger.join().unwrap();
    eprintln!(
        "cluster test: pauses forged with host 0's certificate through its router ({forged:?}); at update {} \
         all 3 actors were active",
        during["update"]
    );
    assert!(forged.routers >= 1, "the forger did not connect: {forged:?}");
}

/// The same TLS, certificate and access checks over loopback (no namespaces): learner and actors on
/// 127.0.0.1, the actors connected directly with their own certificates.
fn loopback_checks(dir: &Path, config: &str, run_dir: &Path, logs: &Path) {
    let _logs_on_failure = LogsOnFailure { logs: logs.to_owned(), run_dir: run_dir.to_owned() };
    let certs = make_certs(dir, "127.0.0.1");
    let certs_s = certs.display().to_string();
    let port = free_port();
    let learner = format!("tls/127.0.0.1:{port}");
    let mut procs = Procs(Vec::new());
    let args = strings(&[
        "--config",
        config,
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--certs",
        &certs_s,
        "--listen",
        &learner,
    ]);
    let args = [args, strings(&["--", "--max-seconds", "240"])].concat();
    procs.start("learner", None, &script("learner.sh"), &args, &logs.join("learner.log"));
    let actors = strings(&[
        "--config",
        config,
        "--connect",
        &learner,
        "--certs",
        &certs_s,
        "--index",
        "0",
        "--actors",
        "3",
    ]);
    procs.start("actors", None, &script("actor.sh"), &actors, &logs.join("actors.log"));
    wait_update(run_dir, 90, "rollouts of all 3 actors trained on", |u| {
        u["actors_active"].as_u64() == Some(3)
    });
    access_checks(None, &learner, &certs, run_dir, HOST0_CLIENT);
    procs.stop("actors");
    procs.stop("learner");
    eprintln!(
        "\n*** cluster test: loopback TLS and access checks passed; namespace checks SKIPPED (see above).\n"
    );
}

/// The measurements of `docs/cluster.md`: learner egress per weights version and frames/s with 1, 2 and
/// 4 actors over the two namespace hosts, host routers against actors connecting directly, TLS
/// against plain TCP. Run by hand (root): `cargo test --release -p omt-tests --test cluster_netns --
/// --ignored bench --nocapture`.
#[test]
#[ignore = "benchmark for docs/cluster.md (needs root, about 6 minutes)"]
fn bench_weights_traffic_and_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401");
    let config = write_config(tmp.path(), &rooms);
    let config_s = config.display().to_string();
    let net = Net::create().expect("the benchmark needs network namespaces (root)");
    let certs = tmp.path().join("certs");
    let out = output_within(
        Command::new("bash")
            .arg(script("make-certs.sh"))
            .args(["--out", certs.to_str().unwrap(), "--learner-host", &format!("{SUBNET}.1"), "--run", RUN])
            .args(["--actors", "4", "--host", "0:0-3", "--host", "1:0-3"]),
        120,
        "make-certs.sh",
    );
    assert!(out.status.success());
    let certs_s = certs.display().to_string();
    let logs = tmp.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let window = Duration::from_secs(15);
    let mut rows = Vec::new();
    let mut weight_bytes = 0;
    let cases: [(usize, bool, bool); 6] = [
        (4, true, true),
        (4, false, true),
        (4, true, false),
        (4, false, false),
        (2, true, true),
        (1, true, true),
    ];
    for (i, &(actors, router, tls)) in cases.iter().enumerate() {
        let run_dir = tmp.path().join(format!("run-{i}"));
        let mut procs = Procs(Vec::new());
        let endpoint = format!("{}/{SUBNET}.1:7447", if tls { "tls" } else { "tcp" });
        let mut args =
            strings(&["--config", &config_s, "--run-dir", run_dir.to_str().unwrap(), "--listen", &endpoint]);
        if tls {
            args.extend(strings(&["--certs", &certs_s]));
        } else {
            args.push("--insecure".into());
        }
        args.extend(strings(&["--", "--max-seconds", "120"]));
        procs.start(
            "learner",
            Some(net.l.as_str()),
            &script("learner.sh"),
            &args,
            &logs.join(format!("learner-{i}.log")),
        );
        let (on_a, on_b) = (actors.div_ceil(2), actors / 2);
        for (host, ns, index, n, first) in [("a", &net.a, 0, on_a, 0), ("b", &net.b, 1, on_b, on_a - on_b)] {
            if n == 0 {
                continue;
            }
            let mut args =
                strings(&["--config", &config_s, "--connect", &endpoint, "--index", &index.to_string()]);
            args.extend(strings(&["--actors", &n.to_string(), "--first-id", &first.to_string()]));
            if tls {
                args.extend(strings(&["--certs", &certs_s]));
            } else {
                // Plain TCP on the host router's loopback listener too.
                args.push("--insecure".into());
            }
            if router {
                args.push("--host-router".into());
            }
            let log = logs.join(format!("host-{host}-{i}.log"));
            procs.start(host, Some(ns.as_str()), &script("actor.sh"), &args, &log);
        }
        wait_update(&run_dir, 120, "every actor active", |u| {
            u["actors_active"].as_u64() == Some(actors as u64)
        });
        if weight_bytes == 0 && tls {
            weight_bytes =
                probe(Some(net.a.as_str()), &endpoint, &certs.join(HOST0_CLIENT), &[], 500).reply_bytes;
        }
        std::thread::sleep(Duration::from_secs(3));
        let (u0, l0, t0) = (last_update(&run_dir).unwrap(), net.bytes(&net.l, "tx_bytes"), Instant::now());
        std::thread::sleep(window);
        let (u1, l1, secs) =
            (last_update(&run_dir).unwrap(), net.bytes(&net.l, "tx_bytes"), t0.elapsed().as_secs_f64());
        let delta = |k: &str| u1["counters"][k].as_u64().unwrap() - u0["counters"][k].as_u64().unwrap();
        let (frames, versions) = (delta("frames"), delta("weights_published").max(1));
        let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
        let row = format!(
            "| {actors} ({on_a}+{on_b}) | {} | {} | {:.2} MB | {:.2} | {:.0} | {} |",
            if router { "host routers" } else { "direct clients" },
            if tls { "TLS" } else { "TCP" },
            (l1 - l0) as f64 / versions as f64 / 1e6,
            (l1 - l0) as f64 / versions as f64 / weight_bytes.max(1) as f64,
            frames as f64 / secs,
            load.split(' ').next().unwrap_or("?"),
        );
        eprintln!("{row}");
        rows.push(row);
        drop(procs);
    }
    eprintln!("\nweights: {weight_bytes} bytes per version\n| actors (host A + B) | topology | transport | learner egress per version | copies | frames/s | load |\n|---|---|---|---|---|---|---|");
    for r in rows {
        eprintln!("{r}");
    }
}

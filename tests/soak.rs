//! The soak (`deploy/soak.sh`; not part of `cargo test`: the test is ignored and runs only
//! with `-- --ignored`): one learner with N supervised local actors on the quick preset's rooms for an
//! hour, with the faults of `tests/faults.rs` (the same code, `omt_tests::hostile`) at seeded random
//! times: kill -9 of a random local actor, kill -9 of the learner followed by `--resume` of the same run
//! folder, bursts of hostile rollout payloads, forged weights and pause heartbeats.
//!
//! It measures what a leak would show: every ~30 s the resident memory (`VmRSS`), threads and open file
//! descriptors of the learner and of every actor process, and the learner's counters (the last line of
//! `updates.jsonl`). A process replaced by a restart is a new incarnation of its role (`learner`,
//! `actor 2`), measured from its own warm-up: its first figures are taken once it has run for the
//! warm-up, its last just before the soak kills or stops it (or at the last ~30 s sample before it
//! died on its own). At the end it stops the learner with SIGTERM and prints a
//! table per incarnation (RSS after warm-up and at the end, growth, fds, threads), the faults applied,
//! the final `summary.json`'s counters and accounting identity; it writes them to `soak.json` and RSS,
//! fds and threads over time to `soak.png` in the output folder. It fails only if the run itself fails:
//! the learner does not resume or stop cleanly, the accounting does not balance, or the final
//! checkpoint does not read back finite. Memory growth is reported, not asserted.
//!
//! Settings (environment): `SOAK_SECONDS` (3600), `SOAK_WARMUP` (180), `SOAK_SAMPLE` (30),
//! `SOAK_ACTORS` (4), `SOAK_SEED` (1), `SOAK_OUT` (`runs/soak` under the workspace; it must not hold a
//! previous soak's `run` folder), `SOAK_ROOMS` (`data/rooms`, holding the quick preset's four rooms).

// A harness run as a test: a failed unwrap fails it (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use omt_learner::eval::plot::{line_charts, Chart, Series};
use omt_tests::hostile::{hostile_payloads, Hostile, Mix, XorShift};
use omt_tests::process::{
    alive, children_named, cmdline, free_port, signal, spawn_exe, usage, wait_until, Children, Usage,
};
use serde_json::{json, Value};

const RUN: &str = "soak";

/// One burst: 400 payloads in the proportions of `tests/faults.rs`'s 2,000.
const BURST: Mix = Mix { garbage: 100, truncated: 80, flipped: 100, each: 40 };

/// What the soak runs, from the environment.
struct Settings {
    seconds: f64,
    warmup: f64,
    sample: f64,
    actors: usize,
    seed: u64,
    out: PathBuf,
    rooms: PathBuf,
}

fn setting<T: std::str::FromStr>(name: &str, default: T) -> T {
    match std::env::var(name) {
        Ok(v) => v.parse().unwrap_or_else(|_| panic!("{name}={v} is not a valid value")),
        Err(_) => default,
    }
}

impl Settings {
    fn from_env() -> Settings {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf();
        let path = |name: &str, default: &str| root.join(setting(name, default.to_owned()));
        Settings {
            seconds: setting("SOAK_SECONDS", 3600.0),
            warmup: setting("SOAK_WARMUP", 180.0),
            sample: setting("SOAK_SAMPLE", 30.0),
            actors: setting("SOAK_ACTORS", 4),
            seed: setting("SOAK_SEED", 1),
            out: path("SOAK_OUT", "runs/soak"),
            rooms: path("SOAK_ROOMS", "data/rooms"),
        }
    }

    fn json(&self) -> Value {
        json!({
            "seconds": self.seconds, "warmup_s": self.warmup, "sample_s": self.sample, "actors": self.actors,
            "seed": self.seed, "out": self.out, "rooms": self.rooms, "burst_payloads": BURST.total(),
        })
    }
}

/// The faults the soak applies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Fault {
    KillActor,
    KillLearner,
    Burst,
    Forge,
}

impl Fault {
    const ALL: [Fault; 4] = [Fault::KillActor, Fault::KillLearner, Fault::Burst, Fault::Forge];

    /// How often per hour (at least once in a shorter run).
    fn per_hour(self) -> f64 {
        match self {
            Fault::KillActor => 6.0,
            Fault::KillLearner => 4.0,
            Fault::Burst => 12.0,
            Fault::Forge => 6.0,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Fault::KillActor => "kill_actor",
            Fault::KillLearner => "kill_learner",
            Fault::Burst => "hostile_burst",
            Fault::Forge => "forged_weights_and_pauses",
        }
    }
}

/// The fault times: uniform between the first warm-up and a tail before the end (so the first
/// incarnations have clean first figures and the last figures follow some quiet time).
fn schedule(s: &Settings, rng: &mut XorShift) -> Vec<(f64, Fault)> {
    let tail = (s.seconds / 10.0).clamp(30.0, 300.0);
    let (from, to) = (s.warmup, s.seconds - tail);
    if to <= from {
        return Vec::new();
    }
    let mut at: Vec<(f64, Fault)> = Fault::ALL
        .iter()
        .flat_map(|&f| {
            let n = (f.per_hour() * (to - from) / 3600.0).round().max(1.0) as usize;
            (0..n).map(|_| (from + rng.unit() * (to - from), f)).collect::<Vec<_>>()
        })
        .collect();
    at.sort_by(|a, b| a.0.total_cmp(&b.0));
    at
}

/// One process incarnation the soak watched.
struct Proc {
    role: String,
    incarnation: usize,
    pid: u32,
    born: f64,
    ended: Option<f64>,
    /// Its figures after its warm-up.
    start: Option<(f64, Usage)>,
    points: Vec<(f64, Usage)>,
}

impl Proc {
    fn last(&self) -> Option<(f64, Usage)> {
        self.points.last().copied()
    }

    fn growth_pct(&self) -> Option<f64> {
        let ((t0, a), (t1, b)) = (self.start?, self.last()?);
        (t1 > t0).then(|| 100.0 * (b.rss_kib as f64 - a.rss_kib as f64) / a.rss_kib as f64)
    }

    fn row(&self) -> Value {
        let u = |p: Option<(f64, Usage)>| {
            p.map(|(t, u)| json!({"t": t, "rss_kib": u.rss_kib, "fds": u.fds, "threads": u.threads}))
        };
        json!({
            "process": self.role, "incarnation": self.incarnation, "pid": self.pid, "born_s": self.born,
            "ended_s": self.ended, "after_warmup": u(self.start), "end": u(self.last()),
            "rss_growth_pct": self.growth_pct(),
            "samples": self.points.iter().map(|&(t, u)| [t, u.rss_kib as f64, u.fds as f64, u.threads as f64]).collect::<Vec<_>>(),
        })
    }
}

/// The soak's state: its processes, its log of faults, what it sent.
struct Soak {
    s: Settings,
    t0: Instant,
    procs: Vec<Proc>,
    events: Vec<Value>,
    counters: Vec<Value>,
    sent: BTreeMap<&'static str, u64>,
    learner_starts: usize,
}

fn utc() -> String {
    let secs = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs()) % 86_400;
    format!("{:02}:{:02}:{:02}", secs / 3600, secs / 60 % 60, secs % 60)
}

fn mib(kib: u64) -> f64 {
    kib as f64 / 1024.0
}

/// The last whole line of a JSONL file (read from its last 256 KiB).
fn last_line(path: &Path) -> Option<Value> {
    let mut f = std::fs::File::open(path).ok()?;
    let len = f.metadata().ok()?.len();
    f.seek(SeekFrom::Start(len.saturating_sub(256 << 10))).ok()?;
    let mut tail = Vec::new();
    f.read_to_end(&mut tail).ok()?;
    String::from_utf8_lossy(&tail).lines().rev().find_map(|l| serde_json::from_str(l).ok())
}

impl Soak {
    fn now(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    fn log(&mut self, kind: &str, detail: String) {
        let t = self.now();
        println!("[{t:7.1} s {} UTC] {kind}: {detail}", utc());
        let _ = std::io::stdout().flush();
        self.events.push(json!({"t": t, "utc": utc(), "kind": kind, "detail": detail}));
    }

    fn live(&self) -> impl Iterator<Item = &Proc> {
        self.procs.iter().filter(|p| p.ended.is_none())
    }

    fn add(&mut self, role: String, pid: u32) {
        let incarnation = self.procs.iter().filter(|p| p.role == role).count();
        let born = self.now();
        self.procs.push(Proc { role, incarnation, pid, born, ended: None, start: None, points: Vec::new() });
    }

    /// Notes processes that ended and actors that started under `learner`.
    fn discover(&mut self, learner: u32) {
        let now = self.now();
        for p in self.procs.iter_mut().filter(|p| p.ended.is_none()) {
            if !alive(p.pid) {
                p.ended = Some(now);
            }
        }
        for pid in children_named(learner, "omt-actor") {
            if self.procs.iter().any(|p| p.pid == pid && p.ended.is_none()) {
                continue;
            }
            let args = cmdline(pid);
            let id = args.iter().position(|a| a == "--actor-id").and_then(|i| args.get(i + 1)).cloned();
            self.add(format!("actor {}", id.unwrap_or_else(|| "?".into())), pid);
        }
    }

    /// Takes the figures of every live process (`all`), or only of those that just ended their warm-up.
    fn sample(&mut self, all: bool) {
        self.sample_where(|_| all);
    }

    /// Takes the figures of the live processes `pick` chooses, and of those that just ended their warm-up.
    fn sample_where(&mut self, pick: impl Fn(&Proc) -> bool) {
        let (now, warmup) = (self.now(), self.s.warmup);
        for p in self.procs.iter_mut().filter(|p| p.ended.is_none()) {
            let first = p.start.is_none() && now - p.born >= warmup;
            if !(pick(p) || first) {
                continue;
            }
            let Some(u) = usage(p.pid) else { continue };
            if first {
                p.start = Some((now, u));
            }
            p.points.push((now, u));
        }
    }

    fn sample_counters(&mut self) {
        let Some(line) = last_line(&self.s.out.join("run/updates.jsonl")) else { return };
        let c = &line["counters"];
        let balanced = serde_json::from_value::<omt_learner::train::accounting::Counters>(c.clone())
            .map(|c| c.balanced_end_to_end())
            .ok();
        let rejected: u64 =
            c["rejected"].as_object().map_or(0, |m| m.values().filter_map(Value::as_u64).sum());
        self.counters.push(json!({
            "t": self.now(), "update": line["update"], "frames": line["frames"], "received": c["received"],
            "accepted": c["accepted"], "rejected": rejected, "trained": c["trained"], "queued": c["queued"],
            "balanced": balanced,
        }));
    }
}

/// The learner's command line: `--resume` after the first.
fn learner_args(s: &Settings, config: &Path, endpoint: &str, resume: bool, remaining: f64) -> Vec<String> {
    let mut args: Vec<String> = ["train", "--config"].map(String::from).to_vec();
    args.push(config.display().to_string());
    args.extend([
        "--run-dir".into(),
        s.out.join("run").display().to_string(),
        "--listen".into(),
        endpoint.into(),
    ]);
    args.extend(["--local-actors".into(), s.actors.to_string()]);
    // A safety net: a learner this harness lost (killed itself) still ends.
    args.extend(["--max-seconds".into(), format!("{:.0}", remaining + 600.0)]);
    if resume {
        args.push("--resume".into());
    }
    args
}

fn write_config(s: &Settings) -> PathBuf {
    let config = s.out.join("config.toml");
    // The quick preset (config/quick.toml) with a frame budget no hour reaches, without its
    // evaluations during training: the soak counts the learner's and the actors' processes and memory.
    let text = format!(
        "preset = \"quick\"\n[run]\nid = \"{RUN}\"\ndir = {:?}\n[env]\ndataset_dir = {:?}\n\
         [a3c]\ntotal_frames = 1000000000000\n[eval]\nevery_frames = 0\n[zenoh]\nconnect_timeout_ms = 2000\n",
        s.out.join("runs").display().to_string(),
        s.rooms.display().to_string()
    );
    std::fs::write(&config, text).unwrap();
    config
}

/// The table of the incarnations, as printed.
fn table(procs: &[Proc]) -> String {
    let mut out = format!(
        "{:<14} {:>7} {:>8} {:>9} {:>14} {:>12} {:>8} {:>9} {:>11}\n",
        "process",
        "pid",
        "lived s",
        "after wu",
        "RSS start MiB",
        "RSS end MiB",
        "growth",
        "fds s/e",
        "threads s/e"
    );
    for p in procs {
        let end = p.last();
        let lived = p.ended.or(end.map(|e| e.0)).unwrap_or(p.born) - p.born;
        let (rss0, fd0, th0) = p.start.map_or(("-".into(), "-".into(), "-".into()), |(_, u)| {
            (format!("{:.1}", mib(u.rss_kib)), u.fds.to_string(), u.threads.to_string())
        });
        let (rss1, fd1, th1) = end.map_or(("-".into(), "-".into(), "-".into()), |(_, u)| {
            (format!("{:.1}", mib(u.rss_kib)), u.fds.to_string(), u.threads.to_string())
        });
        let after = match (p.start, end) {
            (Some((t0, _)), Some((t1, _))) => format!("{:.0}", t1 - t0),
            _ => "-".into(),
        };
        let growth = p.growth_pct().map_or("-".into(), |g| format!("{g:+.1} %"));
        let name = format!("{}#{}", p.role, p.incarnation);
        out += &format!(
            "{name:<14} {:>7} {lived:>8.0} {after:>9} {rss0:>14} {rss1:>12} {growth:>8} {:>9} {:>11}\n",
            p.pid,
            format!("{fd0}/{fd1}"),
            format!("{th0}/{th1}")
        );
    }
    out
}

/// RSS, fds and threads over time, one curve per role (a gap between incarnations).
fn plot(s: &Settings, procs: &[Proc], out: &Path) {
    let palette = [[20, 20, 20], [30, 90, 200], [200, 50, 40], [30, 150, 60], [130, 60, 170], [220, 130, 20]];
    let mut roles: Vec<&str> = procs.iter().map(|p| p.role.as_str()).collect();
    roles.sort();
    roles.dedup();
    let curves = |get: &dyn Fn(&Usage) -> f64| -> Vec<Series> {
        roles
            .iter()
            .enumerate()
            .map(|(i, role)| {
                let mut points = Vec::new();
                for p in procs.iter().filter(|p| p.role == *role) {
                    points.extend(p.points.iter().map(|(t, u)| (*t, get(u))));
                    points.push((p.ended.unwrap_or(s.seconds), f64::NAN));
                }
                Series { name: role.to_uppercase(), color: palette[i % palette.len()], points }
            })
            .collect()
    };
    let charts = [
        Chart {
            title: "RESIDENT MEMORY (MIB)".into(),
            series: curves(&|u| mib(u.rss_kib)),
            bands: Vec::new(),
        },
        Chart { title: "OPEN FILE DESCRIPTORS".into(), series: curves(&|u| u.fds as f64), bands: Vec::new() },
        Chart { title: "THREADS".into(), series: curves(&|u| u.threads as f64), bands: Vec::new() },
    ];
    let title = format!("SOAK: {} ACTORS, {:.0} S, SEED {}", s.actors, s.seconds, s.seed);
    line_charts(out, &title, "SECONDS", &charts).unwrap();
}

/// What the soak drives: the hostile session, the learner (its children guard and pid) and the RNG
/// that picks the victims and forges the payloads.
struct Rig {
    hostile: Hostile,
    kids: Children,
    learner: u32,
    rng: XorShift,
    config: PathBuf,
    exe: PathBuf,
    endpoint: String,
}

impl Rig {
    /// Starts the learner (`--resume` after the first).
    fn start_learner(&mut self, soak: &mut Soak, resume: bool) {
        soak.learner_starts += 1;
        let args = learner_args(&soak.s, &self.config, &self.endpoint, resume, soak.s.seconds - soak.now());
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let log = soak.s.out.join(format!("learner{}.log", soak.learner_starts));
        self.kids.push("learner", spawn_exe(&self.exe, &args, &log));
        self.learner = self.kids.get("learner").id();
        soak.add("learner".into(), self.learner);
    }

    /// Whether the learner can be killed now: a learner killed before its first checkpoint would have
    /// nothing to resume from.
    fn resumable(soak: &Soak) -> bool {
        omt_learner::train::checkpoint::list(&soak.s.out.join("run")).is_ok_and(|c| !c.is_empty())
    }

    fn apply(&mut self, soak: &mut Soak, fault: Fault) {
        match fault {
            Fault::KillActor => self.kill_actor(soak),
            Fault::KillLearner => self.kill_learner(soak),
            Fault::Burst => self.burst(soak),
            Fault::Forge => {
                let epoch = self.hostile.learner_beat().map_or(0, |b| b.epoch);
                self.hostile.forge_weights(epoch);
                self.hostile.forge_pauses(50);
                *soak.sent.entry("forged_weights").or_default() += 12;
                *soak.sent.entry("forged_pauses").or_default() += 50;
                soak.log(fault.name(), format!("12 forged weights (epoch {epoch}), 50 forged pauses"));
            }
        }
    }

    fn kill_actor(&mut self, soak: &mut Soak) {
        let actors: Vec<(String, u32)> =
            soak.live().filter(|p| p.role != "learner").map(|p| (p.role.clone(), p.pid)).collect();
        if actors.is_empty() {
            return soak.log(Fault::KillActor.name(), "no local actor running: skipped".into());
        }
        let (role, pid) = actors[self.rng.below(actors.len())].clone();
        // Its last figures, just before it ends.
        soak.sample_where(|p| p.pid == pid);
        signal(pid, "KILL");
        soak.log(Fault::KillActor.name(), format!("kill -9 {role} (pid {pid})"));
    }

    fn kill_learner(&mut self, soak: &mut Soak) {
        let (learner, before) = (self.learner, self.hostile.learner_beat().map(|b| b.epoch));
        // Its actors, found before the kill: once it is reaped they have another parent.
        let orphans = children_named(learner, "omt-actor");
        soak.sample(true);
        signal(learner, "KILL");
        self.kids.wait_exit("learner", 30, "the learner's exit after SIGKILL");
        wait_until(10, "the killed learner's actors gone", || {
            orphans.iter().all(|&p| !alive(p)).then_some(())
        });
        soak.discover(learner);
        let pause = 1.0 + 4.0 * self.rng.unit();
        soak.log(
            Fault::KillLearner.name(),
            format!("kill -9 learner (pid {learner}); --resume in {pause:.1} s"),
        );
        std::thread::sleep(Duration::from_secs_f64(pause));
        self.start_learner(soak, true);
        let since = Instant::now();
        let epoch = wait_until(300, "a heartbeat of the resumed learner", || {
            self.hostile.learner_beat().map(|b| b.epoch).filter(|&e| Some(e) != before)
        });
        let took = since.elapsed().as_secs_f64();
        soak.log(
            "resumed",
            format!("learner pid {}, epoch {epoch}, heartbeat after {took:.1} s", self.learner),
        );
    }

    fn burst(&mut self, soak: &mut Soak) {
        let Some(real) = self.hostile.rollout() else {
            return soak.log(Fault::Burst.name(), "no real rollout captured yet: skipped".into());
        };
        let (payloads, expected) = hostile_payloads(RUN, &real, &BURST, &mut self.rng);
        self.hostile.send_rollouts(&payloads);
        *soak.sent.entry("payloads").or_default() += payloads.len() as u64;
        for (label, n) in expected {
            *soak.sent.entry(label).or_default() += n;
        }
        soak.log(Fault::Burst.name(), format!("{} hostile rollout payloads", payloads.len()));
    }

    /// Takes the figures and applies the faults when due, until the soak's end.
    fn run(&mut self, soak: &mut Soak, faults: &[(f64, Fault)]) {
        let (mut next_fault, mut next_sample, mut capturing) = (0, 0.0, true);
        while soak.now() < soak.s.seconds {
            soak.discover(self.learner);
            if capturing && self.hostile.rollout().is_some() {
                self.hostile.stop_capturing();
                capturing = false;
                soak.log("captured", "a real rollout for the hostile payloads".into());
            }
            let due = soak.now() >= next_sample;
            soak.sample(due);
            if due {
                soak.sample_counters();
                next_sample += soak.s.sample;
            }
            // A learner kill (and the faults after it) waits for a checkpoint; the figures go on.
            match faults.get(next_fault) {
                Some(&(at, fault))
                    if soak.now() >= at && (fault != Fault::KillLearner || Rig::resumable(soak)) =>
                {
                    next_fault += 1;
                    self.apply(soak, fault);
                }
                _ => std::thread::sleep(Duration::from_secs(1)),
            }
        }
    }

    /// The end: the last figures of everything and the actors' state as their heartbeats show it, then
    /// SIGTERM to the learner. Returns its exit status and the actors' state.
    fn stop(mut self, soak: &mut Soak) -> (std::process::ExitStatus, Vec<Value>) {
        soak.discover(self.learner);
        soak.sample(true);
        soak.sample_counters();
        let epoch = self.hostile.learner_beat().map(|b| b.epoch);
        let actors = self
            .hostile
            .actor_beats()
            .into_iter()
            .map(|(id, b)| {
                let current = Some(b.epoch) == epoch && b.policy_version < 1 << 20;
                json!({"actor": id, "epoch": b.epoch, "policy_version": b.policy_version,
                       "rollouts": b.rollouts, "on_the_learner_s_epoch": current})
            })
            .collect();
        signal(self.learner, "TERM");
        let status = self.kids.wait_exit("learner", 180, "the learner's exit after SIGTERM");
        soak.discover(self.learner);
        soak.log("stop", format!("SIGTERM to the learner (pid {}): {status}", self.learner));
        self.hostile.close();
        (status, actors)
    }
}

/// Prints the soak's figures and writes them to `soak.json` and `soak.png`; returns the final summary.
fn report(
    soak: &Soak,
    status: std::process::ExitStatus,
    actors: Vec<Value>,
) -> (Value, Option<Result<(), String>>) {
    let summary = omt_tests::process::summary(&soak.s.out.join("run"));
    let ckpt = summary["checkpoint"].as_str().map(PathBuf::from);
    // `read` verifies the checksum and that every tensor is finite.
    let finite = ckpt
        .as_deref()
        .map(|c| omt_learner::train::checkpoint::read(c).map(|_| ()).map_err(|e| format!("{e:#}")));
    let counted: BTreeMap<String, u64> = summary["counters"]["rejected"]
        .as_object()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.as_u64().unwrap_or(0))).collect())
        .unwrap_or_default();

    let s = &soak.s;
    let table = table(&soak.procs);
    println!(
        "\n== soak: {} actors, {:.0} s, warm-up {:.0} s, seed {}\n{table}",
        s.actors, s.seconds, s.warmup, s.seed
    );
    // Per role, the incarnation measured longest after its warm-up: the figure a leak shows in.
    let span = |p: &Proc| p.last().unwrap().0 - p.start.unwrap().0;
    let mut longest: BTreeMap<&str, &Proc> = BTreeMap::new();
    for p in soak.procs.iter().filter(|p| p.growth_pct().is_some()) {
        let best = longest.entry(p.role.as_str()).or_insert(p);
        if span(p) > span(best) {
            *best = p;
        }
    }
    let per_role: Vec<String> = longest
        .values()
        .map(|p| {
            format!("{}#{} {:+.1} % over {:.0} s", p.role, p.incarnation, p.growth_pct().unwrap(), span(p))
        })
        .collect();
    println!(
        "RSS growth, per role the incarnation measured longest after its warm-up (goal < 5 %): {}",
        per_role.join("; ")
    );
    let mut applied: BTreeMap<&str, usize> = BTreeMap::new();
    for e in &soak.events {
        if let Some(k) = Fault::ALL.iter().map(|f| f.name()).find(|n| e["kind"] == *n) {
            *applied.entry(k).or_default() += 1;
        }
    }
    println!("faults applied: {applied:?}; sent: {:?}", soak.sent);
    println!("rejections in the final summary (from checkpoints across resumes): {counted:?}");
    let c = &summary["counters"];
    println!(
        "counters: received {} accepted {} trained {} dropped_stale {} dropped_in_queue {} dropped_overflow {} abandoned {} queued {} metrics_write_errors {} checkpoints_failed {}; actor_restarts (last learner) {}; updates {} frames {}",
        c["received"], c["accepted"], c["trained"], c["dropped_stale"], c["dropped_in_queue"], c["dropped_overflow"],
        c["abandoned"], c["queued"], c["metrics_write_errors"], c["checkpoints_failed"], summary["actor_restarts"],
        summary["updates"], summary["frames"]
    );
    println!(
        "accounting: balanced {} -- {}",
        summary["accounting"]["balanced"], summary["accounting"]["identity"]
    );
    println!("final checkpoint: {ckpt:?}, reads back finite: {:?}", finite.as_ref().map(|r| r.is_ok()));
    println!("actors at the end (their heartbeats): {}", Value::Array(actors.clone()));

    let report = json!({
        "settings": s.json(),
        "faults": soak.events,
        "applied": applied,
        "sent": soak.sent,
        "processes": soak.procs.iter().map(Proc::row).collect::<Vec<_>>(),
        "longest_per_role": per_role,
        "counters_over_time": soak.counters,
        "actors_at_end": actors,
        "learner_exit": status.to_string(),
        "summary": {
            "epoch": summary["epoch"], "frames": summary["frames"], "updates": summary["updates"],
            "actor_restarts": summary["actor_restarts"], "counters": summary["counters"],
            "accounting": summary["accounting"], "checkpoint": summary["checkpoint"],
            "checkpoint_finite": finite.as_ref().map(|r| r.is_ok()),
        },
        "table": table,
    });
    let (json_path, png) = (s.out.join("soak.json"), s.out.join("soak.png"));
    std::fs::write(&json_path, serde_json::to_string_pretty(&report).unwrap()).unwrap();
    plot(s, &soak.procs, &png);
    println!("written: {} and {}", json_path.display(), png.display());
    (summary, finite)
}

#[test]
#[ignore = "the soak runs for an hour: deploy/soak.sh runs it with -- --ignored"]
fn soak() {
    let s = Settings::from_env();
    let run = s.out.join("run");
    assert!(
        !run.exists(),
        "{} holds a previous soak (fix: remove it or set SOAK_OUT to another folder)",
        run.display()
    );
    std::fs::create_dir_all(s.out.join("bin")).unwrap();
    // The soak's own copy of the binaries: a rebuild during the hour must not change the omt-actor that
    // a resumed learner starts (its build key would no longer match).
    for b in ["omt-learner", "omt-actor"] {
        std::fs::copy(omt_tests::bin(b), s.out.join("bin").join(b)).unwrap();
    }
    let mut rng = XorShift::new(s.seed);
    let faults = schedule(&s, &mut rng);
    let (endpoint, hostile_ep) =
        (format!("tcp/127.0.0.1:{}", free_port()), format!("tcp/127.0.0.1:{}", free_port()));
    let mut rig = Rig {
        hostile: Hostile::open(RUN, &endpoint, &hostile_ep),
        kids: Children::default(),
        learner: 0,
        rng,
        config: write_config(&s),
        exe: s.out.join("bin/omt-learner"),
        endpoint,
    };
    let mut soak = Soak {
        s,
        t0: Instant::now(),
        procs: Vec::new(),
        events: Vec::new(),
        counters: Vec::new(),
        sent: BTreeMap::new(),
        learner_starts: 0,
    };
    let plan: Vec<String> = faults.iter().map(|(t, f)| format!("{t:.0} s {}", f.name())).collect();
    soak.log("plan", format!("{}; faults at {}", soak.s.json(), plan.join(", ")));
    rig.start_learner(&mut soak, false);
    let epoch =
        wait_until(300, "the learner's first heartbeat", || rig.hostile.learner_beat().map(|b| b.epoch));
    soak.log("start", format!("learner pid {}, epoch {epoch}", rig.learner));
    rig.run(&mut soak, &faults);
    let (status, actors) = rig.stop(&mut soak);
    let (summary, finite) = report(&soak, status, actors);

    assert!(status.success(), "the learner failed at the end: {status}");
    assert_eq!(
        summary["accounting"]["balanced"], true,
        "a payload went uncounted: {}",
        summary["accounting"]
    );
    match finite {
        Some(Ok(())) => {}
        other => panic!("no final checkpoint that reads back finite: {other:?}"),
    }
}

//! The hostile side of the fault runs (`tests/faults.rs`, the soak of `tests/soak.rs`): a second Zenoh
//! session on a run's keys that watches the heartbeats and captures one real rollout, and the payloads
//! it forges from that rollout (garbage, truncated and bit-flipped copies, another protocol version,
//! another feature size, extreme values), forged weights and forged pause heartbeats.
//!
//! One copy for both runs, so the soak applies exactly the faults the CI test asserts on. The session
//! listens on an endpoint of its own and connects to the learner: actors that connect to that endpoint
//! (or learn it from the learner by Zenoh's gossip) receive the forged weights and pauses directly, and
//! their rollouts and heartbeats reach the session.

use std::collections::BTreeMap;
use std::future::IntoFuture;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use omt_common::config::{ZenohConfig, ZenohMode};
use omt_common::wire::{
    keys, Codec, Floats, Limits, NamedTensor, Rollout, Sender, Stats, StoredPrecision, Weights,
};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;

/// A small seeded xorshift generator: the same seed gives the same payloads and the same fault times.
#[derive(Clone, Debug)]
pub struct XorShift(u64);

impl XorShift {
    /// A generator seeded with `seed`, any value (scrambled by splitmix64 first: xorshift's first draws
    /// from a small seed are small, and from 0 it would stay at 0).
    pub fn new(seed: u64) -> XorShift {
        let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        XorShift((z ^ (z >> 31)).max(1))
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    /// A number in `0..n` (`n` > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    /// A number in `[0, 1)`.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// How many payloads of each class one burst holds.
#[derive(Clone, Copy, Debug)]
pub struct Mix {
    /// Random bytes of 1 to 97 bytes (`bad_magic`).
    pub garbage: usize,
    /// The real rollout cut short (`truncated`).
    pub truncated: usize,
    /// The real rollout with one bit flipped past its magic (any verdict: a flipped payload bit may
    /// still decode).
    pub flipped: usize,
    /// Each of: another protocol version (`wrong_version`), another feature size (`model_mismatch`),
    /// features of 3e38 (`extreme_value`).
    pub each: usize,
}

impl Mix {
    /// The burst of `tests/faults.rs`: 2,000 payloads.
    pub const FAULTS: Mix = Mix { garbage: 500, truncated: 400, flipped: 500, each: 200 };

    /// Payloads in the burst.
    pub fn total(&self) -> usize {
        self.garbage + self.truncated + self.flipped + 3 * self.each
    }
}

fn codec(run: &str) -> Codec {
    Codec::new(run, Limits::default()).expect("a valid run id")
}

/// The payloads of a hostile burst forged from `real` (a rollout payload of run `run` captured from the
/// wire) in the proportions of `mix`, drawn from `rng`, with how many of them must be counted under
/// each rejection label.
pub fn hostile_payloads(
    run: &str,
    real: &[u8],
    mix: &Mix,
    rng: &mut XorShift,
) -> (Vec<Vec<u8>>, Vec<(&'static str, u64)>) {
    let codec = codec(run);
    let mut out = Vec::with_capacity(mix.total());
    for i in 0..mix.garbage {
        out.push((0..(i % 97 + 1)).map(|_| rng.next_u64() as u8).collect());
    }
    for _ in 0..mix.truncated {
        let cut = 4 + rng.below(real.len() - 8);
        out.push(real[..cut].to_vec());
    }
    for _ in 0..mix.flipped {
        let mut flipped = real.to_vec();
        let at = 6 + rng.below(real.len() - 6);
        flipped[at] ^= 1 << rng.below(8);
        out.push(flipped);
    }
    let mut other_version = real.to_vec();
    other_version[4] ^= 0xFF;
    let rollout: Rollout = codec.decode(real).expect("the captured rollout decodes");
    let f = rollout.feature_dim as usize;
    let frames = rollout.features.len() / f;
    let wider = Rollout {
        feature_dim: f as u32 + 1,
        features: Floats::from_f32(&vec![0.5; frames * (f + 1)], StoredPrecision::F16),
        ..rollout.clone()
    };
    let wider = codec.encode(&wider).expect("a wider rollout encodes");
    // The codec refuses to encode extreme values: encode features of 0.5 in f32, then overwrite their
    // bytes with 3e38 (the features are the only block of frames x F f32 values of 0.5).
    let mut extreme = codec
        .encode(&Rollout { features: Floats::F32(vec![0.5; frames * f]), ..rollout })
        .expect("an f32 rollout encodes");
    let half: Vec<u8> = std::iter::repeat_n(0.5f32.to_le_bytes(), frames * f).flatten().collect();
    let at = extreme.windows(half.len()).position(|w| w == half.as_slice()).expect("the features' bytes");
    for value in extreme[at..at + half.len()].chunks_exact_mut(4) {
        value.copy_from_slice(&3.0e38f32.to_le_bytes());
    }
    for _ in 0..mix.each {
        out.push(other_version.clone());
        out.push(wider.clone());
        out.push(extreme.clone());
    }
    let each = mix.each as u64;
    let expected = vec![
        ("bad_magic", mix.garbage as u64),
        ("truncated", mix.truncated as u64),
        ("wrong_version", each),
        ("model_mismatch", each),
        ("extreme_value", each),
    ];
    (out, expected)
}

/// A learner heartbeat of epoch 777 asking every actor to pause.
pub fn forged_pause(run: &str) -> Vec<u8> {
    let stats = Stats {
        sender: Sender::Learner,
        epoch: 777,
        policy_version: 0,
        frames: 0,
        episodes: 0,
        rollouts: 0,
        lost: 0,
        process: 777,
        uptime_s: 1.0,
        backlog: 1000,
        pause: true,
    };
    codec(run).encode(&stats).expect("a heartbeat encodes")
}

/// A weights message of `epoch` and `version` whose only tensor fits no model.
pub fn forged_weights(run: &str, epoch: u64, version: u64) -> Vec<u8> {
    let t = NamedTensor { name: "forged".into(), shape: vec![3], data: vec![1.0, 2.0, 3.0] };
    codec(run).encode(&Weights { epoch, version, tensors: vec![t] }).expect("weights encode")
}

/// What the hostile session saw: the newest heartbeat of the learner and of each actor, and one real
/// rollout payload.
#[derive(Default)]
struct Seen {
    learner: Option<Stats>,
    actors: BTreeMap<u32, Stats>,
    rollout: Option<Vec<u8>>,
}

/// The hostile Zenoh session (with its own runtime, so that the blocking tests can drive it).
pub struct Hostile {
    run: String,
    rt: tokio::runtime::Runtime,
    session: zenoh::Session,
    seen: Arc<Mutex<Seen>>,
    subscribers: Vec<Subscriber<()>>,
    capture: Option<Subscriber<()>>,
    rollouts: Publisher<'static>,
    weights: Publisher<'static>,
    heartbeat: Publisher<'static>,
}

impl Hostile {
    /// Opens the session on run `run`, connected to `learner` and listening on `listen` (Zenoh
    /// endpoints such as `tcp/127.0.0.1:7447`); its forged rollouts go out as actor 66's.
    pub fn open(run: &str, learner: &str, listen: &str) -> Hostile {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .expect("a tokio runtime");
        let mut z = ZenohConfig { connect_timeout_ms: 1000, ..ZenohConfig::default() };
        z.actor.connect = vec![learner.to_owned()];
        z.actor.listen = vec![listen.to_owned()];
        // A router like a host's: it routes between the learner and a standalone actor, which (a Zenoh
        // client) may be connected to either after the learner's restart.
        z.actor.mode = ZenohMode::Router;
        let session = rt.block_on(omt_actor::net::open_session(&z)).expect("the hostile session");
        let seen = Arc::new(Mutex::new(Seen::default()));
        let (on_stats, on_rollout, stats_codec) = (seen.clone(), seen.clone(), codec(run));
        // The actors' heartbeats come on `stats`, the learner's on `heartbeat` (its own key, for access
        // control).
        let on_beat = move |s: zenoh::sample::Sample| {
            let Ok(stats) = stats_codec.decode::<Stats>(&s.payload().to_bytes()) else { return };
            let mut seen = on_stats.lock().expect("the seen lock");
            match stats.sender {
                Sender::Learner => seen.learner = Some(stats),
                Sender::Actor(id) => {
                    seen.actors.insert(id, stats);
                }
            }
        };
        let subscribers: Vec<_> = [keys::all_stats(run), keys::heartbeat(run)]
            .into_iter()
            .map(|key| {
                rt.block_on(session.declare_subscriber(key).callback(on_beat.clone()).into_future())
                    .expect("a heartbeat subscriber")
            })
            .collect();
        let capture = rt
            .block_on(
                session
                    .declare_subscriber(keys::rollouts(run))
                    .callback(move |s: zenoh::sample::Sample| {
                        let bytes = s.payload().to_bytes().into_owned();
                        on_rollout.lock().expect("the seen lock").rollout.get_or_insert(bytes);
                    })
                    .into_future(),
            )
            .expect("the rollout subscriber");
        let publisher = |key: String| {
            rt.block_on(
                session.declare_publisher(key).congestion_control(CongestionControl::Block).into_future(),
            )
            .expect("a hostile publisher")
        };
        let (rollouts, weights, heartbeat) = (
            publisher(keys::rollout(run, 66)),
            publisher(keys::weights(run)),
            publisher(keys::heartbeat(run)),
        );
        Hostile {
            run: run.to_owned(),
            rt,
            session,
            seen,
            subscribers,
            capture: Some(capture),
            rollouts,
            weights,
            heartbeat,
        }
    }

    /// The newest learner heartbeat seen.
    pub fn learner_beat(&self) -> Option<Stats> {
        self.seen.lock().expect("the seen lock").learner.clone()
    }

    /// The newest heartbeat seen of actor `id`.
    pub fn actor_beat(&self, id: u32) -> Option<Stats> {
        self.seen.lock().expect("the seen lock").actors.get(&id).cloned()
    }

    /// The newest heartbeat of every actor seen so far.
    pub fn actor_beats(&self) -> BTreeMap<u32, Stats> {
        self.seen.lock().expect("the seen lock").actors.clone()
    }

    /// The first real rollout payload captured, once one arrived.
    pub fn rollout(&self) -> Option<Vec<u8>> {
        self.seen.lock().expect("the seen lock").rollout.clone()
    }

    /// Stops receiving rollouts (the first one captured stays): every actor connected to this session
    /// sends it each rollout while it listens.
    pub fn stop_capturing(&mut self) {
        self.capture = None;
    }

    /// Publishes `payloads` on the rollout key of actor 66, each as one message.
    pub fn send_rollouts(&self, payloads: &[Vec<u8>]) {
        self.rt.block_on(async {
            for p in payloads {
                self.rollouts.put(p.clone()).await.expect("publishing a hostile rollout");
            }
        });
    }

    /// Forged weights, four times each and 150 ms apart: a wrong shape at epoch `u64::MAX`, and at
    /// `epoch` versions `u64::MAX` and 2^40. Apart, because between two of its steps an actor looks at
    /// the newest broadcast first and at older ones only when it refuses it, so a forgery followed at
    /// once by an honest version is never examined (nor counted).
    pub fn forge_weights(&self, epoch: u64) {
        self.rt.block_on(async {
            for _ in 0..4 {
                for (epoch, version) in [(u64::MAX, 0), (epoch, u64::MAX), (epoch, 1 << 40)] {
                    let forged = forged_weights(&self.run, epoch, version);
                    self.weights.put(forged).await.expect("publishing forged weights");
                    tokio::time::sleep(Duration::from_millis(150)).await;
                }
            }
        });
    }

    /// `n` forged pause heartbeats of another epoch, 20 ms apart.
    pub fn forge_pauses(&self, n: usize) {
        self.rt.block_on(async {
            for _ in 0..n {
                self.heartbeat.put(forged_pause(&self.run)).await.expect("publishing a forged pause");
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        });
    }

    /// Closes the session (at most 5 s).
    pub fn close(self) {
        let Hostile { rt, session, subscribers, capture, rollouts, weights, heartbeat, .. } = self;
        drop((subscribers, capture, rollouts, weights, heartbeat));
        rt.block_on(async {
            let _ = tokio::time::timeout(Duration::from_secs(5), session.close().into_future()).await;
        });
    }
}

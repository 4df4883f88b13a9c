//! The messages that actors and the learner exchange over Zenoh, and the rules every decoded one must
//! pass before anything uses it.
//!
//! Actors and the learner never import each other: they meet only here. Every payload is framed as a
//! [`Header`] (magic, protocol version, message kind, run id) followed by the message body, encoded with
//! bincode 1.3 (fixed-width integers, little endian, a byte limit). A decoder first reads the header
//! alone, so a peer running another protocol version gets [`Reason::WrongVersion`] rather than a
//! confusing layout error, then decodes the body and runs its `validate`: sizes that agree with each
//! other, finite values within the [`bounds`], actions below 9, bounded lengths. Anything else is a
//! [`WireError`] whose [`Reason`] is a stable counter label; no input can make a decoder panic. What the
//! wire alone cannot know, whether a rollout fits the receiving model, is [`Rollout::check_fit`] against
//! a [`ModelFit`]. `docs/protocol.md` is the prose version of this module.

use std::collections::HashSet;

use bincode::Options;
use half::f16;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::action::NUM_ACTIONS;
use crate::dims::{GRID_CELLS, WORD_DIM};
use crate::model::weights::{copy_named, FitError};
use crate::objects::NUM_OBJECTS;

mod packed;

/// Version of the message layout; bump it on any change to a message or to the header.
pub const PROTOCOL_VERSION: u16 = 7;

/// First four bytes of every omt payload, so that a stray publication on an omt key is told apart
/// from a message of another version.
pub const MAGIC: [u8; 4] = *b"OMTw";

/// The magnitudes a decoded rollout's values may have ([`Reason::Extreme`] beyond them).
///
/// Finite is not enough: a value of 3e38 passes a finiteness check and overflows the first layer, and one
/// such rollout made every weight NaN within one update. Each bound sits far above what an
/// honest actor sends and far below what overflows f32 arithmetic in the learner's update.
pub mod bounds {
    /// Largest |scene feature|: the largest f16 value, so a feature means the same in either
    /// [`super::StoredPrecision`] (the datasets' features lie in 0 to 5.6, `docs/dataset.md`).
    pub const MAX_ABS_FEATURE: f32 = 65504.0;
    /// Largest |object context grid cell|: cells are cosine similarities (in [0, 1] as the sim writes
    /// them), with room for rounding.
    pub const MAX_ABS_GRID: f32 = 1.01;
    /// Largest |word vector element|: the vectors are L2-normalised, so no element exceeds 1.
    pub const MAX_ABS_WORD: f32 = 1.01;
    /// Largest |reward| (unclipped): the task gives +5, -0.01 and S_bbox x `env.bbox_reward_scale`
    /// (at most the scale, which the config keeps at or below this bound).
    pub const MAX_ABS_REWARD: f32 = 1000.0;
    /// Smallest behaviour log-probability of a taken action: an action of probability e^-50 (2e-22) is
    /// never sampled, while V-trace and PPO ratios `exp(log pi - log mu)` stay below e^50, far from
    /// overflow.
    pub const MIN_BEHAVIOUR_LOGP: f32 = -50.0;
    /// Largest |recurrent state value| (an LSTM's h lies in [-1, 1]; its c grows by at most 1 a step).
    pub const MAX_ABS_RECURRENT: f32 = 65504.0;
}

/// The Zenoh key expressions of one run. `run` must pass [`check_run_id`].
pub mod keys {
    /// Where actor `actor` publishes its rollouts.
    pub fn rollout(run: &str, actor: u32) -> String {
        format!("omt/{run}/rollout/{actor}")
    }

    /// What the learner subscribes to: the rollouts of every actor.
    pub fn rollouts(run: &str) -> String {
        format!("omt/{run}/rollout/*")
    }

    /// Where the learner publishes each new weight version.
    pub fn weights(run: &str) -> String {
        format!("omt/{run}/weights")
    }

    /// The learner's queryable that answers with the latest weights (late joiners ask it).
    pub fn weights_latest(run: &str) -> String {
        format!("omt/{run}/weights/latest")
    }

    /// Where actor `actor` publishes its [`super::Stats`] heartbeats: a key per actor, so that access
    /// control binds a heartbeat to a certificate as it binds rollouts.
    pub fn stats(run: &str, actor: u32) -> String {
        format!("omt/{run}/stats/{actor}")
    }

    /// What the learner (and monitoring) subscribe to: the heartbeats of every actor.
    pub fn all_stats(run: &str) -> String {
        format!("omt/{run}/stats/*")
    }

    /// The actor id a per-actor key ([`rollout`], [`stats`]) ends with; `None` for any other key.
    pub fn actor_of(key: &str) -> Option<u32> {
        let (_, last) = key.rsplit_once('/')?;
        // A canonical number only: "07" or "+7" would be a second key for actor 7.
        last.parse::<u32>().ok().filter(|id| id.to_string() == last)
    }

    /// Where the learner publishes its [`super::Stats`] heartbeat (with the flow-control flag). A key of
    /// its own, apart from the actors' stats, so that access control can let only the learner put it
    /// (`docs/cluster.md`): an actor's certificate must not be able to pause every actor.
    pub fn heartbeat(run: &str) -> String {
        format!("omt/{run}/heartbeat")
    }
}

/// A run id that cannot be one chunk of a Zenoh key expression ([`check_run_id`]).
#[derive(Clone, Debug, PartialEq, Eq, Error)]
#[error("run id {0:?} cannot be part of a Zenoh key: use 1-128 characters from A-Z, a-z, 0-9, '_', '-', '.'")]
pub struct RunIdError(pub String);

/// Checks that `run` can be one chunk of a key expression: 1-128 characters of `A-Z a-z 0-9 _ - .`.
pub fn check_run_id(run: &str) -> Result<(), RunIdError> {
    let ok_char = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.');
    if run.is_empty() || run.len() > 128 || !run.chars().all(ok_char) {
        return Err(RunIdError(run.to_owned()));
    }
    Ok(())
}

/// Why a payload was rejected; [`Reason::label`] is the counter label the learner reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Reason {
    /// Longer than the configured byte limit, or a length prefix that would exceed it.
    TooLarge,
    /// Ended before the message did.
    Truncated,
    /// Bytes that do not decode as the expected message (garbage, or bytes left over).
    Malformed,
    /// Does not start with [`MAGIC`]: not an omt message.
    BadMagic,
    /// Another [`PROTOCOL_VERSION`].
    WrongVersion,
    /// Another message kind than the key carries.
    WrongKind,
    /// Another run id than this process's.
    WrongRun,
    /// A NaN or infinite value.
    NonFinite,
    /// A finite value beyond its [`bounds`] (a feature of 3e38, a log-probability of -1e30, ...).
    Extreme,
    /// Lengths that disagree with each other.
    InconsistentSizes,
    /// A value outside its range (action >= 9, object id >= 147, SPL outside [0, 1], ...).
    OutOfRange,
    /// More steps, frames, tensors or elements than the limits allow.
    TooLong,
    /// Episode flags that contradict each other.
    BadFlags,
    /// A rollout or heartbeat whose body names another actor than the key it arrived on (which access
    /// control binds to a certificate).
    WrongActor,
    /// A rollout whose sequence number its process already used (a replay), or lower.
    Replayed,
    /// A valid message that does not fit the receiver's model ([`Rollout::check_fit`]): another feature
    /// size, a memory prefix too short without its episode start, a missing or foreign recurrent state.
    ModelMismatch,
}

impl Reason {
    /// Every reason, in counter order.
    pub const ALL: [Reason; 16] = [
        Reason::TooLarge,
        Reason::Truncated,
        Reason::Malformed,
        Reason::BadMagic,
        Reason::WrongVersion,
        Reason::WrongKind,
        Reason::WrongRun,
        Reason::NonFinite,
        Reason::Extreme,
        Reason::InconsistentSizes,
        Reason::OutOfRange,
        Reason::TooLong,
        Reason::BadFlags,
        Reason::ModelMismatch,
        Reason::WrongActor,
        Reason::Replayed,
    ];

    /// Stable snake_case label, used as a counter name and in metrics files.
    pub fn label(self) -> &'static str {
        match self {
            Reason::TooLarge => "too_large",
            Reason::Truncated => "truncated",
            Reason::Malformed => "malformed",
            Reason::BadMagic => "bad_magic",
            Reason::WrongVersion => "wrong_version",
            Reason::WrongKind => "wrong_kind",
            Reason::WrongRun => "wrong_run",
            Reason::NonFinite => "non_finite",
            Reason::Extreme => "extreme_value",
            Reason::InconsistentSizes => "inconsistent_sizes",
            Reason::OutOfRange => "out_of_range",
            Reason::TooLong => "too_long",
            Reason::BadFlags => "bad_flags",
            Reason::ModelMismatch => "model_mismatch",
            Reason::WrongActor => "wrong_actor",
            Reason::Replayed => "replayed",
        }
    }

    fn fix(self) -> &'static str {
        match self {
            Reason::TooLarge => {
                "give every process of the run the same config and dataset (the byte limit of each message kind follows a3c.max_t, the model and the feature size), or raise `zenoh.max_message_bytes`"
            }
            Reason::Truncated | Reason::Malformed | Reason::BadMagic => {
                "only omt processes of the same build may publish on omt/<run>/...; check what else publishes there"
            }
            Reason::WrongVersion => "run the same omt version on every actor and the learner",
            Reason::WrongKind => "publish each message kind on its own key (docs/protocol.md)",
            Reason::WrongRun => "give every process of a run the same `run.id`, and different runs different ids",
            Reason::NonFinite
            | Reason::Extreme
            | Reason::OutOfRange
            | Reason::InconsistentSizes
            | Reason::BadFlags => "the sender built an invalid message: this is a bug in the sender",
            Reason::ModelMismatch => {
                "give the actors and the learner the same `[model]` config and datasets built with the same encoder"
            }
            Reason::WrongActor => {
                "an actor publishes only under its own id (omt/<run>/rollout/<id>); check what else holds this key's certificate"
            }
            Reason::Replayed => {
                "every start of an actor draws a new process id; a replay comes from something other than an omt actor"
            }
            Reason::TooLong => {
                "give every process of the run the same config (rollouts have at most a3c.max_t steps; the other limits follow the model)"
            }
        }
    }
}

/// A rejected payload: the [`Reason`] (a counter label) and what exactly was wrong.
#[derive(Clone, Debug, PartialEq, Error)]
#[error("invalid omt message ({}): {detail} (fix: {})", reason.label(), reason.fix())]
pub struct WireError {
    /// The counter label.
    pub reason: Reason,
    /// The offending field and value.
    pub detail: String,
}

fn err(reason: Reason, detail: impl Into<String>) -> WireError {
    WireError { reason, detail: detail.into() }
}

/// Bounds that every decoded message must respect; they keep a hostile or buggy peer from making the
/// learner allocate without limit.
///
/// [`Limits::default`] is the widest the wire allows; a run uses [`Limits::of_run`], derived from its
/// config and model: rollouts of at most `a3c.max_t` steps, a byte limit per message kind from the sizes
/// that kind really has (a rollout's frames, features and state; the model's weights), so that a
/// payload is refused by its length alone (`too_large`) before anything is decoded.
#[derive(Clone, Debug, PartialEq)]
pub struct Limits {
    /// Largest payload of any kind, in bytes (`zenoh.max_message_bytes`, also Zenoh's defragmentation
    /// limit).
    pub max_message_bytes: u64,
    /// Largest [`Rollout`] payload, in bytes.
    pub max_rollout_bytes: u64,
    /// Largest [`Weights`] payload, in bytes.
    pub max_weights_bytes: u64,
    /// Largest [`Stats`] payload, in bytes.
    pub max_stats_bytes: u64,
    /// Most steps in one rollout.
    pub max_steps: usize,
    /// Most context (memory prefix) frames before a rollout's first step.
    pub max_context: usize,
    /// Largest scene feature width.
    pub max_feature_dim: usize,
    /// Most named tensors in a weights message.
    pub max_tensors: usize,
    /// Most f32 values in a weights message (all tensors together).
    pub max_weight_elements: usize,
    /// Most f32 values of recurrent state in a rollout.
    pub max_recurrent_elements: usize,
    /// Longest tensor or scene name.
    pub max_name_len: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message_bytes: 256 << 20,
            max_rollout_bytes: 256 << 20,
            max_weights_bytes: 256 << 20,
            max_stats_bytes: 256 << 20,
            max_steps: 512,
            max_context: 128,
            max_feature_dim: 8192,
            max_tensors: 4096,
            max_weight_elements: 64 << 20,
            max_recurrent_elements: 1 << 20,
            max_name_len: 256,
        }
    }
}

/// Bytes of header, length prefixes and scalar fields any message may add to its arrays (a run id is
/// at most 64 bytes; every message has fewer than 64 fields).
const FRAMING_BYTES: u64 = 1024;

/// Bytes a Zenoh session's reassembly limit allows beyond the largest payload it receives, for Zenoh's
/// own framing (key expression, encoding, extensions).
pub const TRANSPORT_MARGIN: u64 = 64 << 10;

/// Bytes of the largest [`Stats`] payload (a few scalars).
pub const STATS_BYTES: u64 = 4096;

/// Context frames a run accepts however small its own model's memory: an actor of a larger memory
/// (up to the paper's 32 and beyond) may join, and the learner keeps the newest frames it needs.
pub const FOREIGN_CONTEXT: usize = 128;

/// Recurrent state values a run accepts however small its own model's state: the paper's
/// baseline-lstm (`[2, 3, 512]`), so that a rollout of another LSTM size is told apart as a model
/// mismatch ([`Rollout::check_fit`]) rather than refused as too long.
pub const FOREIGN_RECURRENT: usize = 2 * 3 * 512;

/// An upper bound on the bytes of a rollout with `steps` steps, `context` prefix frames, features of
/// `feature_dim` values and `recurrent` values of recurrent state, in f32 (f16 takes less), with an
/// episode summary whose scene name has `name_len` bytes.
pub fn rollout_bytes(
    steps: usize,
    context: usize,
    feature_dim: usize,
    recurrent: usize,
    name_len: usize,
) -> u64 {
    let frames = (context + steps + 1) as u64;
    let per_frame = 4 * (feature_dim as u64 + GRID_CELLS as u64);
    // Per step: action u8, behaviour log-prob and reward f32, two flags, the dropout key u32.
    let per_step = 1 + 4 + 4 + 1 + 1 + 4;
    FRAMING_BYTES
        + frames.saturating_mul(per_frame)
        + steps as u64 * per_step
        + 4 * WORD_DIM as u64
        + 4 * recurrent as u64
        + 8 * 4
        // The dropout keys' option tag and length.
        + 9
        + name_len as u64
}

/// The bytes of a [`Weights`] payload of tensors `(name length, dimensions, elements)`.
pub fn weights_bytes(tensors: impl IntoIterator<Item = (usize, usize, usize)>) -> u64 {
    let body: u64 = tensors
        .into_iter()
        .map(|(name, dims, elems)| 3 * 8 + name as u64 + 4 * dims as u64 + 4 * elems as u64)
        .sum();
    FRAMING_BYTES + body
}

/// What a run's messages are made of, from its config and model ([`Limits::of_run`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunSizes {
    /// Steps per rollout at most (`a3c.max_t`).
    pub max_t: usize,
    /// Prefix frames the model's memory uses (`ModelConfig::context_len`).
    pub context: usize,
    /// Scene feature width (the dataset's).
    pub feature_dim: usize,
    /// f32 values of the recurrent state a rollout carries (0 without).
    pub recurrent: usize,
    /// `(name length, dimensions, elements)` of every variable of the model (one weights message).
    pub tensors: Vec<(usize, usize, usize)>,
}

impl RunSizes {
    /// The sizes of a run of `model` with rollouts of at most `max_t` steps.
    pub fn of_model(model: &crate::model::Model, max_t: usize) -> RunSizes {
        let tensors = model
            .var_store()
            .variables()
            .iter()
            .map(|(name, t)| (name.len(), t.size().len(), t.numel()))
            .collect();
        RunSizes {
            max_t,
            context: model.context_len(),
            feature_dim: model.feature_dim().max(0) as usize,
            recurrent: model.config().recurrent_elements(),
            tensors,
        }
    }
}

impl Limits {
    /// The limits of a run of `sizes` under a transport that carries at most `max_message_bytes`: steps
    /// up to `max_t`, prefixes up to the model's context or [`FOREIGN_CONTEXT`], whichever is larger, a
    /// recurrent state up to the model's or [`FOREIGN_RECURRENT`], exactly the model's weights, and byte
    /// limits per kind from those sizes. An
    /// error (naming the size and the fix) when a message of this run would not fit the transport.
    pub fn of_run(sizes: &RunSizes, max_message_bytes: u64) -> Result<Limits, String> {
        let wide = Limits::default();
        if sizes.feature_dim == 0 || sizes.feature_dim > wide.max_feature_dim {
            return Err(format!(
                "scene features of {} values: the wire carries 1 to {} (fix: build the rooms with another encoder)",
                sizes.feature_dim, wide.max_feature_dim
            ));
        }
        let max_context = sizes.context.max(FOREIGN_CONTEXT);
        let max_recurrent = sizes.recurrent.max(FOREIGN_RECURRENT);
        let max_rollout_bytes =
            rollout_bytes(sizes.max_t, max_context, sizes.feature_dim, max_recurrent, wide.max_name_len);
        let max_weights_bytes = weights_bytes(sizes.tensors.iter().copied());
        for (what, bytes, fix) in [
            ("a rollout", max_rollout_bytes, "a smaller model.memory, a3c.max_t or recurrent state"),
            ("one weights version", max_weights_bytes, "a smaller model"),
        ] {
            if bytes > max_message_bytes {
                return Err(format!(
                    "{what} of this run takes up to {bytes} bytes, above zenoh.max_message_bytes = {max_message_bytes} \
                     (fix: raise zenoh.max_message_bytes on every process, or use {fix})"
                ));
            }
        }
        let weight_elements = sizes.tensors.iter().map(|&(_, _, e)| e).sum();
        Ok(Limits {
            max_message_bytes,
            max_rollout_bytes,
            max_weights_bytes,
            max_stats_bytes: STATS_BYTES.min(max_message_bytes),
            max_steps: sizes.max_t,
            max_context,
            max_feature_dim: wide.max_feature_dim,
            max_tensors: sizes.tensors.len(),
            max_weight_elements: weight_elements,
            max_recurrent_elements: max_recurrent,
            max_name_len: wide.max_name_len,
        })
    }

    /// The byte limit of a message of `kind`: its own, within the transport's.
    pub fn max_bytes(&self, kind: Kind) -> u64 {
        let own = match kind {
            Kind::Rollout => self.max_rollout_bytes,
            Kind::Weights => self.max_weights_bytes,
            Kind::Stats => self.max_stats_bytes,
        };
        own.min(self.max_message_bytes)
    }
}

/// The kinds of message; a key carries exactly one kind.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Kind {
    /// [`Rollout`], on `omt/<run>/rollout/<actor>`.
    Rollout,
    /// [`Weights`], on `omt/<run>/weights` and as the reply of `omt/<run>/weights/latest`.
    Weights,
    /// [`Stats`], on `omt/<run>/stats` (actors) and `omt/<run>/heartbeat` (the learner).
    Stats,
}

/// What precedes every message body.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Always [`MAGIC`].
    pub magic: [u8; 4],
    /// The sender's [`PROTOCOL_VERSION`].
    pub protocol: u16,
    /// The kind of the body that follows.
    pub kind: Kind,
    /// The run the message belongs to.
    pub run: String,
}

/// A message body: its kind and the rules a decoded one must pass.
pub trait Message: Serialize + DeserializeOwned {
    /// The kind written into the header.
    const KIND: Kind;
    /// Checks every size, range and flag; called on encode and on decode.
    fn validate(&self, limits: &Limits) -> Result<(), WireError>;
}

/// Encodes and decodes the messages of one run under one set of [`Limits`].
#[derive(Clone, Debug)]
pub struct Codec {
    run: String,
    limits: Limits,
}

impl Codec {
    /// A codec for run `run`; the id must pass [`check_run_id`].
    pub fn new(run: &str, limits: Limits) -> Result<Codec, RunIdError> {
        check_run_id(run)?;
        Ok(Codec { run: run.to_owned(), limits })
    }

    /// The run id this codec writes and expects.
    pub fn run(&self) -> &str {
        &self.run
    }

    /// The limits this codec enforces.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    fn options(&self, kind: Kind) -> impl Options {
        bincode::DefaultOptions::new()
            .with_fixint_encoding()
            .with_little_endian()
            .with_limit(self.limits.max_bytes(kind))
    }

    /// Validates `msg` and encodes it with its header. A validation error here is a sender bug.
    pub fn encode<M: Message>(&self, msg: &M) -> Result<Vec<u8>, WireError> {
        msg.validate(&self.limits)?;
        let header =
            Header { magic: MAGIC, protocol: PROTOCOL_VERSION, kind: M::KIND, run: self.run.clone() };
        self.options(M::KIND).serialize(&(&header, msg)).map_err(|e| decode_error(&e))
    }

    /// Decodes and validates a message of kind `M`; never panics, whatever `bytes` hold. A payload
    /// longer than the byte limit of its kind is refused before anything is decoded.
    pub fn decode<M: Message>(&self, bytes: &[u8]) -> Result<M, WireError> {
        let limit = self.limits.max_bytes(M::KIND);
        if bytes.len() as u64 > limit {
            return Err(err(
                Reason::TooLarge,
                format!("{} bytes, limit {limit} for a {:?}", bytes.len(), M::KIND),
            ));
        }
        if bytes.len() < MAGIC.len() || bytes[..MAGIC.len()] != MAGIC {
            return Err(err(Reason::BadMagic, "payload does not start with the omt magic bytes"));
        }
        let header: Header =
            self.options(M::KIND).allow_trailing_bytes().deserialize(bytes).map_err(|e| decode_error(&e))?;
        if header.protocol != PROTOCOL_VERSION {
            return Err(err(
                Reason::WrongVersion,
                format!("protocol {} received, this build speaks {PROTOCOL_VERSION}", header.protocol),
            ));
        }
        if header.kind != M::KIND {
            return Err(err(
                Reason::WrongKind,
                format!("{:?} received where {:?} was expected", header.kind, M::KIND),
            ));
        }
        if header.run != self.run {
            return Err(err(
                Reason::WrongRun,
                format!("run {:?} received, this is run {:?}", header.run, self.run),
            ));
        }
        let (_, msg): (Header, M) = self.options(M::KIND).deserialize(bytes).map_err(|e| decode_error(&e))?;
        msg.validate(&self.limits)?;
        Ok(msg)
    }
}

fn decode_error(e: &bincode::Error) -> WireError {
    match &**e {
        bincode::ErrorKind::SizeLimit => err(Reason::TooLarge, "a length exceeds the byte limit"),
        bincode::ErrorKind::Io(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => {
            err(Reason::Truncated, "payload ended inside the message")
        }
        other => err(Reason::Malformed, other.to_string()),
    }
}

/// Whether `x` is finite and of magnitude at most `max_abs` (false for NaN and infinities).
fn within(x: f32, max_abs: f32) -> bool {
    x.is_finite() && x.abs() <= max_abs
}

/// StoredPrecision of observations on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StoredPrecision {
    /// 4 bytes per value, exact.
    F32,
    /// 2 bytes per value (IEEE half); values beyond +-65504 become infinite and are rejected.
    F16,
}

/// A flat array of observation values in one [`StoredPrecision`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Floats {
    /// Exact values.
    F32(#[serde(with = "packed")] Vec<f32>),
    /// IEEE half-precision bit patterns.
    F16(#[serde(with = "packed")] Vec<u16>),
}

impl Floats {
    /// Packs `values` in `precision`.
    pub fn from_f32(values: &[f32], precision: StoredPrecision) -> Floats {
        match precision {
            StoredPrecision::F32 => Floats::F32(values.to_vec()),
            StoredPrecision::F16 => Floats::F16(values.iter().map(|&v| f16::from_f32(v).to_bits()).collect()),
        }
    }

    /// Number of values.
    pub fn len(&self) -> usize {
        match self {
            Floats::F32(v) => v.len(),
            Floats::F16(v) => v.len(),
        }
    }

    /// Whether there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The precision the values travel in.
    pub fn precision(&self) -> StoredPrecision {
        match self {
            Floats::F32(_) => StoredPrecision::F32,
            Floats::F16(_) => StoredPrecision::F16,
        }
    }

    /// The values as f32 (a copy; f16 values widen exactly).
    pub fn to_f32(&self) -> Vec<f32> {
        match self {
            Floats::F32(v) => v.clone(),
            Floats::F16(v) => v.iter().map(|&b| f16::from_bits(b).to_f32()).collect(),
        }
    }

    /// Index of the first NaN or infinite value, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        match self {
            Floats::F32(v) => v.iter().position(|x| !x.is_finite()),
            Floats::F16(v) => v.iter().position(|&b| !f16::from_bits(b).is_finite()),
        }
    }

    /// The first value that is not finite or whose magnitude exceeds `max_abs`, with its index.
    fn first_outside(&self, max_abs: f32) -> Option<(usize, f32)> {
        let outside = |x: f32| !within(x, max_abs);
        match self {
            Floats::F32(v) => v.iter().position(|&x| outside(x)).map(|i| (i, v[i])),
            Floats::F16(v) => v
                .iter()
                .position(|&b| outside(f16::from_bits(b).to_f32()))
                .map(|i| (i, f16::from_bits(v[i]).to_f32())),
        }
    }
}

/// The target of one episode segment of a rollout.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Target {
    /// Object id in the reference vocabulary (`objects::OBJECT_NAMES`).
    pub object: u16,
    /// The target's word vector, [`WORD_DIM`] values (the decoder query of OMT).
    #[serde(with = "packed")]
    pub word: Vec<f32>,
}

/// Per-step data of a rollout; all vectors have one entry per step.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Steps {
    /// Action index taken, below 9 (`action::Action` order).
    pub actions: Vec<u8>,
    /// Log-probability of that action under the behaviour policy (the actor's weights).
    pub behaviour_logp: Vec<f32>,
    /// Reward received (unclipped; the learner clips when configured to).
    pub rewards: Vec<f32>,
    /// The episode ended for good after this step (Done chosen): no bootstrap.
    pub terminated: Vec<bool>,
    /// The episode was cut after this step (step cap): bootstrap from the value of the next frame.
    pub truncated: Vec<bool>,
}

impl Steps {
    /// Number of steps.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether there are no steps.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    /// Whether the episode ended (either way) after step `t`.
    pub fn done(&self, t: usize) -> bool {
        self.terminated[t] || self.truncated[t]
    }
}

/// Recurrent state (for example an LSTM's h and c) of the behaviour model before the first frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RecurrentState {
    /// Shape of `data`, row-major.
    pub shape: Vec<u32>,
    /// The values.
    #[serde(with = "packed")]
    pub data: Vec<f32>,
}

/// One finished episode, reported by the actor that ran it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Scene name, for example `FloorPlan1`.
    pub scene: String,
    /// Target object id.
    pub target: u16,
    /// Sum of the (unclipped) rewards.
    pub episode_return: f32,
    /// Steps taken.
    pub length: u32,
    /// Whether Done was chosen with the target visible.
    pub success: bool,
    /// Success weighted by path length for this episode, in [0, 1].
    pub spl: f32,
}

/// Up to `max_t` steps of one environment within one episode, with the observations the learner needs
/// to rebuild every step's memory window.
///
/// As in the reference A3C, an episode's end closes its rollout: only the last step may be terminated
/// or truncated, so a rollout has one episode and one target, and may be shorter than `max_t`.
/// Frames are the observations, in time order: `context` prefix frames (the earlier frames of the same
/// episode that fill the memory window of step 0, at most T - 1; fewer only when the episode began
/// there, which `starts_episode` says), then the frame each step acts on, then the successor of the
/// last step (whose value bootstraps the return unless the last step terminated). Hence
/// `frames = context + steps + 1`, and step t acts on frame `context + t`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    /// The actor process that produced it.
    pub actor: u32,
    /// A random id of the sending process, drawn at its start (its heartbeats' [`Stats::process`]).
    pub process: u64,
    /// The process's count of rollouts before this one: the learner rejects a `(process, seq)` it has
    /// seen, or one below the highest of that process ([`Reason::Replayed`]).
    pub seq: u64,
    /// The environment inside that actor.
    pub env: u32,
    /// [`Weights::epoch`] of the weights that chose the actions.
    pub policy_epoch: u64,
    /// Weight version that chose the actions (for the policy-lag check and V-trace).
    pub policy_version: u64,
    /// Width F of a scene feature.
    pub feature_dim: u32,
    /// Number of prefix frames before the first step's frame.
    pub context: u32,
    /// Frame 0 is the first frame of its episode (nothing earlier belongs in any memory window).
    pub starts_episode: bool,
    /// Scene features, frames x F, row-major.
    pub features: Floats,
    /// Object context grids, frames x 256, row-major `[y][x]`.
    pub grids: Floats,
    /// Per-step data.
    pub steps: Steps,
    /// The episode's target.
    pub target: Target,
    /// Behaviour model's recurrent state before frame 0, for recurrent models.
    pub recurrent: Option<RecurrentState>,
    /// The episode's summary, present exactly when the last step ends the episode.
    pub episode: Option<EpisodeSummary>,
    /// The dropout key each step acted with (`model::Observations::dropout_keys`; one per step): the
    /// learner draws the same masks from them and so recomputes the policy that acted. `None`: no
    /// dropout while acting, or fresh masks.
    pub dropout_keys: Option<Vec<u32>>,
}

impl Rollout {
    /// Number of frames the layout requires: context + steps + 1.
    pub fn expected_frames(&self) -> usize {
        self.context as usize + self.steps.len() + 1
    }

    /// Frame that step `t` acts on; its successor is the next frame.
    pub fn frame_of_step(&self, t: usize) -> usize {
        self.context as usize + t
    }

    /// Whether the episode ends with this rollout's last step.
    pub fn ends_episode(&self) -> bool {
        self.steps.len().checked_sub(1).is_some_and(|t| self.steps.done(t))
    }

    /// Total environment steps carried (the learner's frame count).
    pub fn env_steps(&self) -> usize {
        self.steps.len()
    }
}

fn check_len(what: &str, got: usize, want: usize) -> Result<(), WireError> {
    if got != want {
        return Err(err(
            Reason::InconsistentSizes,
            format!("{what} has {got} entries, the layout needs {want}"),
        ));
    }
    Ok(())
}

fn check_finite(what: &str, values: &[f32]) -> Result<(), WireError> {
    match values.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(err(Reason::NonFinite, format!("{what}[{i}] = {}", values[i]))),
        None => Ok(()),
    }
}

/// The error of value `x` at `what[i]` outside `[-max_abs, max_abs]`: non-finite or extreme.
fn outside(what: &str, i: usize, x: f32, max_abs: f32) -> WireError {
    if x.is_finite() {
        err(Reason::Extreme, format!("{what}[{i}] = {x:e}, beyond the bound {max_abs}"))
    } else {
        err(Reason::NonFinite, format!("{what}[{i}] = {x}"))
    }
}

/// Checks that every value is finite and of magnitude at most `max_abs` (one pass).
fn check_bounded(what: &str, values: &[f32], max_abs: f32) -> Result<(), WireError> {
    match values.iter().position(|&x| !within(x, max_abs)) {
        Some(i) => Err(outside(what, i, values[i], max_abs)),
        None => Ok(()),
    }
}

fn check_floats(what: &str, values: &Floats, max_abs: f32) -> Result<(), WireError> {
    match values.first_outside(max_abs) {
        Some((i, x)) => Err(outside(what, i, x, max_abs)),
        None => Ok(()),
    }
}

fn check_max(what: &str, got: usize, max: usize) -> Result<(), WireError> {
    if got > max {
        return Err(err(Reason::TooLong, format!("{what} = {got}, limit {max}")));
    }
    Ok(())
}

impl Message for Rollout {
    const KIND: Kind = Kind::Rollout;

    fn validate(&self, limits: &Limits) -> Result<(), WireError> {
        self.check_sizes(limits)?;
        self.check_steps()?;
        self.check_observations(limits)?;
        self.check_episode(limits)
    }
}

/// The parts of [`Rollout`]'s validation, in the order they run.
impl Rollout {
    /// Step count, context and feature width within the limits; one value per step in every array.
    fn check_sizes(&self, limits: &Limits) -> Result<(), WireError> {
        let n = self.steps.len();
        if n == 0 {
            return Err(err(Reason::InconsistentSizes, "rollout has no steps"));
        }
        check_max("steps", n, limits.max_steps)?;
        check_max("context", self.context as usize, limits.max_context)?;
        check_max("feature_dim", self.feature_dim as usize, limits.max_feature_dim)?;
        if self.feature_dim == 0 {
            return Err(err(Reason::InconsistentSizes, "feature_dim is 0"));
        }
        check_len("behaviour_logp", self.steps.behaviour_logp.len(), n)?;
        check_len("rewards", self.steps.rewards.len(), n)?;
        check_len("terminated", self.steps.terminated.len(), n)?;
        check_len("truncated", self.steps.truncated.len(), n)?;
        if let Some(keys) = &self.dropout_keys {
            check_len("dropout_keys", keys.len(), n)?;
        }
        Ok(())
    }

    /// Actions, behaviour log-probabilities, rewards and the end-of-episode flags of every step.
    fn check_steps(&self) -> Result<(), WireError> {
        let n = self.steps.len();
        if let Some(t) = self.steps.actions.iter().position(|&a| a as usize >= NUM_ACTIONS) {
            return Err(err(
                Reason::OutOfRange,
                format!("actions[{t}] = {}, must be < {NUM_ACTIONS}", self.steps.actions[t]),
            ));
        }
        check_finite("behaviour_logp", &self.steps.behaviour_logp)?;
        check_bounded("rewards", &self.steps.rewards, bounds::MAX_ABS_REWARD)?;
        if let Some(t) = self.steps.behaviour_logp.iter().position(|&l| l > 0.0) {
            return Err(err(
                Reason::OutOfRange,
                format!("behaviour_logp[{t}] = {} > 0", self.steps.behaviour_logp[t]),
            ));
        }
        if let Some(t) = self.steps.behaviour_logp.iter().position(|&l| l < bounds::MIN_BEHAVIOUR_LOGP) {
            return Err(err(
                Reason::Extreme,
                format!(
                    "behaviour_logp[{t}] = {:e}, below the floor {}",
                    self.steps.behaviour_logp[t],
                    bounds::MIN_BEHAVIOUR_LOGP
                ),
            ));
        }
        if let Some(t) = (0..n).find(|&t| self.steps.terminated[t] && self.steps.truncated[t]) {
            return Err(err(Reason::BadFlags, format!("step {t} is both terminated and truncated")));
        }

        if let Some(t) = (0..n - 1).find(|&t| self.steps.done(t)) {
            return Err(err(
                Reason::BadFlags,
                format!("step {t} of {n} ends the episode: an episode end must close its rollout"),
            ));
        }
        Ok(())
    }

    /// The observations (features, grids), the target and the recurrent state: sizes and bounds.
    fn check_observations(&self, limits: &Limits) -> Result<(), WireError> {
        let frames = self.expected_frames();
        check_len("features", self.features.len(), frames * self.feature_dim as usize)?;
        check_len("grids", self.grids.len(), frames * GRID_CELLS)?;
        check_floats("features", &self.features, bounds::MAX_ABS_FEATURE)?;
        check_floats("grids", &self.grids, bounds::MAX_ABS_GRID)?;

        if self.target.object as usize >= NUM_OBJECTS {
            return Err(err(Reason::OutOfRange, format!("target.object = {}", self.target.object)));
        }
        check_len("target.word", self.target.word.len(), WORD_DIM)?;
        check_bounded("target.word", &self.target.word, bounds::MAX_ABS_WORD)?;

        if let Some(rec) = &self.recurrent {
            let elems = rec.shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d as usize));
            let elems = elems.ok_or_else(|| err(Reason::TooLong, "recurrent shape overflows"))?;
            check_max("recurrent elements", elems, limits.max_recurrent_elements)?;
            check_len("recurrent.data", rec.data.len(), elems)?;
            check_bounded("recurrent.data", &rec.data, bounds::MAX_ABS_RECURRENT)?;
        }
        Ok(())
    }

    /// The episode summary: present exactly when the rollout ends an episode, and consistent with it.
    fn check_episode(&self, limits: &Limits) -> Result<(), WireError> {
        if self.episode.is_some() != self.ends_episode() {
            return Err(err(
                Reason::InconsistentSizes,
                format!(
                    "episode summary {}, but the last step {} the episode",
                    if self.episode.is_some() { "present" } else { "missing" },
                    if self.ends_episode() { "ends" } else { "does not end" }
                ),
            ));
        }
        if let Some(ep) = &self.episode {
            check_max("episode.scene length", ep.scene.len(), limits.max_name_len)?;
            if ep.target != self.target.object {
                return Err(err(
                    Reason::InconsistentSizes,
                    format!("episode.target = {}, the rollout's target is {}", ep.target, self.target.object),
                ));
            }
            check_finite("episode", &[ep.episode_return, ep.spl])?;
            if !(0.0..=1.0).contains(&ep.spl) || (!ep.success && ep.spl != 0.0) {
                return Err(err(
                    Reason::OutOfRange,
                    format!("episode.spl = {} (success {})", ep.spl, ep.success),
                ));
            }
        }
        Ok(())
    }
}

/// What a rollout must be to fit the receiving learner's model; the wire alone cannot know it, so the
/// learner's gate checks it after decoding ([`Rollout::check_fit`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelFit {
    /// The model's scene feature width F.
    pub feature_dim: usize,
    /// Prefix frames the model's memory window needs (`Model::context_len`, T - 1 for OMT).
    pub context: usize,
    /// Shape `[2, layers, hidden]` of the recurrent state the model needs (baseline-lstm), or `None`
    /// for a model without one.
    pub recurrent: Option<Vec<u32>>,
}

impl Rollout {
    /// Checks that this (valid) rollout fits the model `fit` describes: the same feature width; a
    /// memory prefix of at least `fit.context` frames unless the episode began within it (a longer
    /// one is fine: an actor with a larger memory sends more, the learner keeps the newest); the
    /// recurrent state exactly when the model has one, of its shape. A mismatch is
    /// [`Reason::ModelMismatch`]: a config difference between sender and receiver, not a broken message.
    pub fn check_fit(&self, fit: &ModelFit) -> Result<(), WireError> {
        let mismatch = |detail: String| err(Reason::ModelMismatch, format!("actor {}: {detail}", self.actor));
        if self.feature_dim as usize != fit.feature_dim {
            return Err(mismatch(format!(
                "scene features of {} values, the model takes {}",
                self.feature_dim, fit.feature_dim
            )));
        }
        if (self.context as usize) < fit.context && !self.starts_episode {
            return Err(mismatch(format!(
                "{} context frames without the episode start, the model's memory needs {}",
                self.context, fit.context
            )));
        }
        match (&fit.recurrent, &self.recurrent) {
            (None, None) => Ok(()),
            (Some(want), Some(got)) if got.shape == *want => Ok(()),
            (Some(want), Some(got)) => {
                Err(mismatch(format!("recurrent state of shape {:?}, the model's is {want:?}", got.shape)))
            }
            (Some(want), None) => Err(mismatch(format!("no recurrent state, the model needs {want:?}"))),
            (None, Some(got)) => {
                Err(mismatch(format!("a recurrent state {:?}, the model has none", got.shape)))
            }
        }
    }
}

/// One named parameter tensor, f32, row-major.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NamedTensor {
    /// The variable's path in the model (`p / "encoder"` names), the same as in checkpoints.
    pub name: String,
    /// Dimensions.
    pub shape: Vec<u32>,
    /// Values.
    #[serde(with = "packed")]
    pub data: Vec<f32>,
}

/// A weight version, broadcast by the learner and served to late joiners.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    /// Identifies one learner incarnation (chosen at its start, above the epoch of the checkpoint it
    /// resumes). A learner resumed from a checkpoint publishes versions again from the checkpoint's,
    /// possibly below what its previous incarnation published; actors therefore switch to any version of
    /// a higher epoch, never to a lower epoch (fencing: an old learner that is still running cannot take
    /// its actors back), and the learner drops rollouts of another epoch as stale.
    pub epoch: u64,
    /// Increases by one with each published version within an epoch; actors switch only to a higher one,
    /// at most a bounded step ahead ([`Weights::succession`]).
    pub version: u64,
    /// Every trainable variable of the model, sorted by name.
    pub tensors: Vec<NamedTensor>,
}

impl Message for Weights {
    const KIND: Kind = Kind::Weights;

    fn validate(&self, limits: &Limits) -> Result<(), WireError> {
        check_max("tensors", self.tensors.len(), limits.max_tensors)?;
        let mut names = HashSet::with_capacity(self.tensors.len());
        let mut total = 0usize;
        for t in &self.tensors {
            if t.name.is_empty() {
                return Err(err(Reason::InconsistentSizes, "a tensor has an empty name"));
            }
            check_max("tensor name length", t.name.len(), limits.max_name_len)?;
            if !names.insert(t.name.as_str()) {
                return Err(err(Reason::InconsistentSizes, format!("tensor {:?} appears twice", t.name)));
            }
            let elems = t.shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d as usize));
            let elems =
                elems.ok_or_else(|| err(Reason::TooLong, format!("shape of {:?} overflows", t.name)))?;
            check_len(&format!("tensor {:?}", t.name), t.data.len(), elems)?;
            total = total.saturating_add(elems);
            check_max("weight elements", total, limits.max_weight_elements)?;
            check_finite(&format!("tensor {:?}", t.name), &t.data)?;
        }
        Ok(())
    }
}

/// Errors of moving weights between a `tch::nn::VarStore` and a [`Weights`] message.
#[derive(Debug, Error)]
pub enum WeightsError {
    /// The message and the model do not have the same variables.
    #[error(
        "weights version {version} do not fit this model: {detail} (fix: run the actor and the learner with the same `model` config)"
    )]
    Mismatch {
        /// The version received.
        version: u64,
        /// Which variable differs and how.
        detail: String,
    },
    /// A tensor operation failed.
    #[error("copying weights: {0}")]
    Tch(#[from] tch::TchError),
}

/// How weights relate to the weights `(epoch, version)` a receiver runs ([`Weights::succession`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Succession {
    /// A higher epoch, or a higher version of the same epoch within the allowed step: take it.
    Newer,
    /// The same epoch at the same or a lower version: already superseded, ignore it.
    NotNewer,
    /// A lower epoch: fenced off (a learner that a newer one replaced).
    OlderEpoch,
    /// The same epoch, more versions ahead than allowed: a forged or corrupted version number.
    TooFarAhead,
}

impl Weights {
    /// How these weights relate to the running weights `current`: any weights follow none; a higher
    /// epoch is newer whatever its version; within one epoch a version is newer when it is above the
    /// current one by at most `max_step`.
    pub fn succession(&self, current: Option<(u64, u64)>, max_step: u64) -> Succession {
        let Some((epoch, version)) = current else { return Succession::Newer };
        if self.epoch > epoch {
            Succession::Newer
        } else if self.epoch < epoch {
            Succession::OlderEpoch
        } else if self.version <= version {
            Succession::NotNewer
        } else if self.version - version > max_step {
            Succession::TooFarAhead
        } else {
            Succession::Newer
        }
    }

    /// Snapshot of every variable of `vs` (moved to the CPU as f32), sorted by name.
    pub fn from_var_store(epoch: u64, version: u64, vs: &tch::nn::VarStore) -> Result<Weights, WeightsError> {
        let mut vars: Vec<(String, tch::Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let mut tensors = Vec::with_capacity(vars.len());
        for (name, t) in vars {
            let t = t.detach().to_device(tch::Device::Cpu).to_kind(tch::Kind::Float).contiguous();
            let shape = t.size().iter().map(|&d| d as u32).collect();
            let data = Vec::<f32>::try_from(t.flatten(0, -1))?;
            tensors.push(NamedTensor { name, shape, data });
        }
        Ok(Weights { epoch, version, tensors })
    }

    /// Copies every tensor into the variable of the same name in `vs` ([`copy_named`]): the names and
    /// shapes must match exactly, both ways, and every value be finite. All of it is checked before the
    /// first copy, so weights that do not fit leave the model as it was (a forged message cannot
    /// half-overwrite it).
    pub fn load_into(&self, vs: &mut tch::nn::VarStore) -> Result<(), WeightsError> {
        let mismatch = |detail: String| WeightsError::Mismatch { version: self.version, detail };
        let mut tensors = Vec::with_capacity(self.tensors.len());
        for nt in &self.tensors {
            let shape: Vec<i64> = nt.shape.iter().map(|&d| d as i64).collect();
            let t = tch::Tensor::from_slice(&nt.data).f_reshape(&shape).map_err(|_| {
                mismatch(format!("{:?} holds {} values, not a {shape:?} tensor", nt.name, nt.data.len()))
            })?;
            tensors.push((nt.name.clone(), t));
        }
        copy_named(vs, &tensors).map_err(|e| match e {
            FitError::Tensor { source, .. } => WeightsError::Tch(source),
            e => mismatch(e.to_string()),
        })
    }
}

/// Who sent a [`Stats`] heartbeat.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Sender {
    /// An actor process, by id.
    Actor(u32),
    /// The learner.
    Learner,
}

/// A heartbeat with a process's running totals, published on `omt/<run>/stats` (actors) or
/// `omt/<run>/heartbeat` (the learner).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Who sends it.
    pub sender: Sender,
    /// The learner's epoch (learner), or the epoch of the weights the sender runs (actor). Actors obey
    /// only the `pause` of a learner heartbeat of the epoch whose weights they run, so a second learner on
    /// the run id (an old one still running) cannot stall them.
    pub epoch: u64,
    /// Weight version the sender runs (actor) or last published (learner).
    pub policy_version: u64,
    /// Environment steps taken (actor) or consumed (learner).
    pub frames: u64,
    /// Episodes finished (actor) or reported (learner).
    pub episodes: u64,
    /// Rollouts published (actor) or accepted (learner).
    pub rollouts: u64,
    /// Rollouts whose publication failed at the sender (actor; logged there, never received); 0 from
    /// the learner.
    pub lost: u64,
    /// A random id of the sending process, drawn at its start: tells the incarnations of one actor id
    /// apart (their totals restart from zero), so a receiver can sum them.
    pub process: u64,
    /// Seconds since the sender started.
    pub uptime_s: f64,
    /// Rollouts queued at the learner, not yet trained on (learner); 0 from an actor.
    pub backlog: u64,
    /// The learner asks its actors to pause: its backlog reached `learner.max_backlog_rollouts` and has
    /// not yet fallen to half of it (flow control: actors that outrun the learner only make rollouts
    /// that age out, on CPU the learner needs). Always false from an actor.
    pub pause: bool,
}

impl Message for Stats {
    const KIND: Kind = Kind::Stats;

    fn validate(&self, _limits: &Limits) -> Result<(), WireError> {
        if !self.uptime_s.is_finite() || self.uptime_s < 0.0 {
            return Err(err(Reason::NonFinite, format!("uptime_s = {}", self.uptime_s)));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const F: usize = 8;

    fn codec() -> Codec {
        Codec::new("test-run", Limits::default()).unwrap()
    }

    /// A rollout of 5 steps whose episode terminates at the last step, after a prefix of 2 frames.
    fn rollout(precision: StoredPrecision) -> Rollout {
        let steps = Steps {
            actions: vec![0, 1, 1, 2, 8],
            behaviour_logp: vec![-2.0, -1.5, -2.2, -0.1, -3.0],
            rewards: vec![-0.01, 0.2, -0.01, 0.3, 1.0],
            terminated: vec![false, false, false, false, true],
            truncated: vec![false; 5],
        };
        let frames = 2 + 5 + 1;
        let features: Vec<f32> = (0..frames * F).map(|i| i as f32 * 0.25).collect();
        let grids: Vec<f32> = (0..frames * GRID_CELLS).map(|i| (i % 7) as f32 / 7.0).collect();
        Rollout {
            actor: 3,
            process: 0,
            seq: 0,
            env: 1,
            policy_epoch: 9,
            policy_version: 42,
            feature_dim: F as u32,
            context: 2,
            starts_episode: true,
            features: Floats::from_f32(&features, precision),
            grids: Floats::from_f32(&grids, precision),
            steps,
            target: Target { object: 14, word: (0..WORD_DIM).map(|i| i as f32 / 300.0).collect() },
            recurrent: Some(RecurrentState { shape: vec![2, 3], data: vec![0.5; 6] }),
            dropout_keys: Some(vec![7, 0, 0xFFFF_FFFF, 42, 9]),
            episode: Some(EpisodeSummary {
                scene: "FloorPlan1".into(),
                target: 14,
                episode_return: 1.48,
                length: 7,
                success: true,
                spl: 0.75,
            }),
        }
    }

    /// The byte bounds of [`Limits::of_run`] hold the largest message of a run, with little to spare,
    /// and each kind is refused by its own limit.
    #[test]
    fn run_limits_fit_the_largest_messages_and_refuse_larger_ones() {
        let mut r = rollout(StoredPrecision::F32);
        let (steps, context, rec) = (r.steps.len(), 9, r.recurrent.as_ref().unwrap().data.len());
        r.context = context as u32;
        let frames = context + steps + 1;
        r.features = Floats::from_f32(&vec![0.5; frames * F], StoredPrecision::F32);
        r.grids = Floats::from_f32(&vec![0.5; frames * GRID_CELLS], StoredPrecision::F32);
        r.episode.as_mut().unwrap().scene = "x".repeat(256);
        let w = weights();
        let tensors = w.tensors.iter().map(|t| (t.name.len(), t.shape.len(), t.data.len())).collect();
        let sizes = RunSizes { max_t: steps, context, feature_dim: F, recurrent: rec, tensors };
        let limits = Limits::of_run(&sizes, 1 << 30).unwrap();
        let max = (limits.max_steps, limits.max_context, limits.max_recurrent_elements);
        assert_eq!(max, (5, FOREIGN_CONTEXT, FOREIGN_RECURRENT));
        // The prefix allowance is FOREIGN_CONTEXT frames; at exactly the model's context the bound is tight.
        let tight = rollout_bytes(steps, context, F, rec, 256);
        let c = Codec::new("test-run", limits.clone()).unwrap();
        let (rb, wb) = (c.encode(&r).unwrap().len() as u64, c.encode(&w).unwrap().len() as u64);
        assert!(rb <= tight && tight - rb < 2048, "rollout of {rb} bytes, bound {tight}");
        assert!(wb <= limits.max_weights_bytes && limits.max_weights_bytes - wb < 2048, "weights {wb}");
        assert!(limits.max_bytes(Kind::Stats) < 1 << 13);
        // A payload longer than its kind's limit is refused by its length, before decoding.
        let long = vec![0u8; limits.max_rollout_bytes as usize + 1];
        assert_eq!(c.decode::<Rollout>(&long).unwrap_err().reason, Reason::TooLarge);
        assert_eq!(c.decode::<Stats>(&vec![0u8; 1 << 13]).unwrap_err().reason, Reason::TooLarge);
        // One step more than max_t is too long.
        let mut longer = rollout(StoredPrecision::F32);
        longer.steps.actions.insert(0, 1);
        longer.steps.behaviour_logp.insert(0, -1.0);
        longer.steps.rewards.insert(0, 0.0);
        longer.steps.terminated.insert(0, false);
        longer.steps.truncated.insert(0, false);
        longer.features = Floats::from_f32(&vec![0.5; 9 * F], StoredPrecision::F32);
        longer.grids = Floats::from_f32(&vec![0.5; 9 * GRID_CELLS], StoredPrecision::F32);
        assert_eq!(c.encode(&longer).unwrap_err().reason, Reason::TooLong);
        // A run whose rollouts the transport cannot carry is refused, naming the fix.
        let e = Limits::of_run(&RunSizes { feature_dim: 8192, context: 4000, ..sizes.clone() }, 64 << 20);
        assert!(e.unwrap_err().contains("zenoh.max_message_bytes"));
        assert!(Limits::of_run(&RunSizes { feature_dim: 0, ..sizes }, 1 << 30).is_err());
    }

    fn weights() -> Weights {
        Weights {
            epoch: 9,
            version: 7,
            tensors: vec![
                NamedTensor {
                    name: "a.weight".into(),
                    shape: vec![2, 3],
                    data: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
                },
                NamedTensor { name: "a.bias".into(), shape: vec![2], data: vec![-1.0, 1.0] },
            ],
        }
    }

    fn stats() -> Stats {
        Stats {
            sender: Sender::Actor(2),
            epoch: 9,
            policy_version: 3,
            frames: 100,
            episodes: 2,
            rollouts: 20,
            lost: 1,
            process: 0xfeed,
            uptime_s: 1.5,
            backlog: 0,
            pause: false,
        }
    }

    #[test]
    fn every_message_round_trips() {
        let c = codec();
        for p in [StoredPrecision::F32, StoredPrecision::F16] {
            let r = rollout(p);
            assert_eq!(c.decode::<Rollout>(&c.encode(&r).unwrap()).unwrap(), r);
        }
        let w = weights();
        assert_eq!(c.decode::<Weights>(&c.encode(&w).unwrap()).unwrap(), w);
        let s = stats();
        assert_eq!(c.decode::<Stats>(&c.encode(&s).unwrap()).unwrap(), s);
        let s = Stats { sender: Sender::Learner, backlog: 70, pause: true, ..stats() };
        assert_eq!(c.decode::<Stats>(&c.encode(&s).unwrap()).unwrap(), s);
    }

    #[test]
    fn layout_helpers_follow_the_episode_end() {
        let r = rollout(StoredPrecision::F32);
        assert_eq!((0..5).map(|t| r.frame_of_step(t)).collect::<Vec<_>>(), [2, 3, 4, 5, 6]);
        assert_eq!(r.expected_frames(), 8);
        assert!(r.ends_episode());
        let mut open = r.clone();
        open.steps.terminated[4] = false;
        assert!(!open.ends_episode());
    }

    #[test]
    fn f16_observations_are_close_and_smaller() {
        let c = codec();
        let r32 = rollout(StoredPrecision::F32);
        let r16 = rollout(StoredPrecision::F16);
        let (b32, b16) = (c.encode(&r32).unwrap().len(), c.encode(&r16).unwrap().len());
        // Every observation value (features and grids) travels in 2 bytes instead of 4.
        let values = r32.features.len() + r32.grids.len();
        assert_eq!(b32 - b16, 2 * values, "f16 {b16} bytes vs f32 {b32} bytes");
        for (a, b) in r32.features.to_f32().iter().zip(r16.features.to_f32()) {
            assert!((a - b).abs() <= a.abs() * 1e-3 + 1e-3, "{a} vs {b}");
        }
    }

    fn reason(res: Result<impl std::fmt::Debug, WireError>) -> Reason {
        res.expect_err("must be rejected").reason
    }

    #[test]
    fn truncated_payloads_are_rejected_at_every_length() {
        let c = codec();
        let bytes = c.encode(&rollout(StoredPrecision::F16)).unwrap();
        for len in 0..bytes.len() {
            let r = reason(c.decode::<Rollout>(&bytes[..len]));
            assert!(matches!(r, Reason::Truncated | Reason::BadMagic), "len {len}: {r:?}");
        }
        let mut longer = bytes.clone();
        longer.push(0);
        assert_eq!(reason(c.decode::<Rollout>(&longer)), Reason::Malformed);
    }

    #[test]
    fn garbage_is_rejected_without_panic() {
        let c = codec();
        assert_eq!(reason(c.decode::<Rollout>(b"hello, world")), Reason::BadMagic);
        // Garbage after a valid magic: a deterministic pseudo-random stream.
        let mut x = 0x1234_5678_9abc_def0u64;
        for trial in 0..200 {
            let mut bytes = MAGIC.to_vec();
            for _ in 0..(trial * 13 % 500) {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                bytes.push(x as u8);
            }
            assert!(c.decode::<Rollout>(&bytes).is_err());
            assert!(c.decode::<Weights>(&bytes).is_err());
        }
        // A valid header followed by a huge length prefix must hit the limit, not allocate.
        let mut bytes = c.encode(&weights()).unwrap();
        let header_len = 4 + 2 + 4 + 8 + "test-run".len();
        bytes.truncate(header_len + 8);
        bytes.extend_from_slice(&u64::MAX.to_le_bytes());
        assert!(matches!(reason(c.decode::<Weights>(&bytes)), Reason::TooLarge | Reason::Truncated));
    }

    #[test]
    fn wrong_version_kind_and_run_are_named() {
        let c = codec();
        let mut bytes = c.encode(&stats()).unwrap();
        bytes[4] = bytes[4].wrapping_add(1);
        let e = c.decode::<Stats>(&bytes).unwrap_err();
        assert_eq!(e.reason, Reason::WrongVersion);
        assert!(e.to_string().contains("same omt version"), "{e}");
        assert_eq!(reason(c.decode::<Rollout>(&c.encode(&stats()).unwrap())), Reason::WrongKind);
        let other = Codec::new("other-run", Limits::default()).unwrap();
        assert_eq!(reason(c.decode::<Stats>(&other.encode(&stats()).unwrap())), Reason::WrongRun);
        let small = Codec::new("test-run", Limits { max_message_bytes: 64, ..Limits::default() }).unwrap();
        assert_eq!(reason(small.decode::<Weights>(&c.encode(&weights()).unwrap())), Reason::TooLarge);
    }

    /// Encodes a corrupted message without the encoder's validation, as a buggy peer would.
    fn raw(msg: &impl Message, kind: Kind) -> Vec<u8> {
        let header = Header { magic: MAGIC, protocol: PROTOCOL_VERSION, kind, run: "test-run".into() };
        bincode::DefaultOptions::new().with_fixint_encoding().serialize(&(&header, msg)).unwrap()
    }

    fn rollout_reason(edit: impl FnOnce(&mut Rollout)) -> Reason {
        let mut r = rollout(StoredPrecision::F32);
        edit(&mut r);
        assert_eq!(reason(codec().encode(&r)), reason(codec().decode::<Rollout>(&raw(&r, Kind::Rollout))));
        reason(codec().decode::<Rollout>(&raw(&r, Kind::Rollout)))
    }

    #[test]
    fn invalid_rollouts_are_rejected_with_their_reason() {
        use Reason::*;
        assert_eq!(rollout_reason(|r| r.steps.actions[2] = 9), OutOfRange);
        assert_eq!(rollout_reason(|r| r.steps.rewards[0] = f32::NAN), NonFinite);
        assert_eq!(rollout_reason(|r| r.steps.behaviour_logp[4] = f32::NEG_INFINITY), NonFinite);
        assert_eq!(rollout_reason(|r| r.features = Floats::F16(vec![0x7c00; 8 * F])), NonFinite);
        assert_eq!(rollout_reason(|r| r.target.word[0] = f32::INFINITY), NonFinite);
        assert_eq!(rollout_reason(|r| r.episode.as_mut().unwrap().spl = f32::NAN), NonFinite);
        assert_eq!(
            rollout_reason(|r| {
                r.steps.rewards.pop();
            }),
            InconsistentSizes
        );
        assert_eq!(rollout_reason(|r| r.feature_dim = 7), InconsistentSizes);
        assert_eq!(rollout_reason(|r| r.context = 3), InconsistentSizes);
        assert_eq!(rollout_reason(|r| r.target.word.push(0.0)), InconsistentSizes);
        assert_eq!(rollout_reason(|r| r.recurrent.as_mut().unwrap().shape = vec![4, 4]), InconsistentSizes);
        assert_eq!(rollout_reason(|r| r.dropout_keys.as_mut().unwrap().push(3)), InconsistentSizes);
        // The summary must be there exactly when the last step ends the episode, for its target.
        assert_eq!(rollout_reason(|r| r.steps.terminated[4] = false), InconsistentSizes);
        assert_eq!(rollout_reason(|r| r.episode = None), InconsistentSizes);
        assert_eq!(rollout_reason(|r| r.episode.as_mut().unwrap().target = 16), InconsistentSizes);
        // An episode end inside the rollout, or both flags at once.
        assert_eq!(rollout_reason(|r| r.steps.truncated[1] = true), BadFlags);
        assert_eq!(rollout_reason(|r| r.steps.truncated[4] = true), BadFlags);
        assert_eq!(rollout_reason(|r| r.target.object = 147), OutOfRange);
        assert_eq!(rollout_reason(|r| r.episode.as_mut().unwrap().spl = 1.5), OutOfRange);
        assert_eq!(rollout_reason(|r| r.steps.behaviour_logp[0] = 0.5), OutOfRange);
        assert_eq!(
            rollout_reason(|r| {
                r.steps = Steps::default();
                r.episode = None;
            }),
            InconsistentSizes
        );
        assert_eq!(
            rollout_reason(|r| {
                r.steps.actions = vec![0; 600];
            }),
            TooLong
        );
    }

    #[test]
    fn extreme_values_are_rejected_and_the_bounds_themselves_pass() {
        // Finite values up to 3.4e38 used to pass and poisoned the model in one update.
        let extreme: [fn(&mut Rollout); 8] = [
            |r| r.features = Floats::F32(vec![3.0e38; r.features.len()]),
            |r| r.features = Floats::F32(vec![-7.0e4; r.features.len()]),
            |r| r.grids = Floats::F32(vec![1.5; r.grids.len()]),
            |r| r.target.word[3] = -2.0,
            |r| r.steps.rewards[2] = 3.4e38,
            |r| r.steps.rewards[0] = -1.0e4,
            |r| r.steps.behaviour_logp[1] = -1.0e30,
            |r| r.recurrent.as_mut().unwrap().data[0] = 1.0e9,
        ];
        for (i, edit) in extreme.into_iter().enumerate() {
            assert_eq!(rollout_reason(edit).label(), "extreme_value", "edit {i}");
        }
        let mut at_bounds = rollout(StoredPrecision::F32);
        at_bounds.features = Floats::F32(vec![65504.0; at_bounds.features.len()]);
        at_bounds.grids = Floats::F32(vec![1.0; at_bounds.grids.len()]);
        at_bounds.target.word[0] = -1.0;
        at_bounds.steps.rewards[0] = -1000.0;
        at_bounds.steps.behaviour_logp[0] = -50.0;
        let c = codec();
        assert_eq!(c.decode::<Rollout>(&c.encode(&at_bounds).unwrap()).unwrap(), at_bounds);
    }

    #[test]
    fn invalid_weights_are_rejected_with_their_reason() {
        let check = |edit: fn(&mut Weights)| {
            let mut w = weights();
            edit(&mut w);
            reason(codec().decode::<Weights>(&raw(&w, Kind::Weights)))
        };
        assert_eq!(check(|w| w.tensors[0].data[3] = f32::NAN), Reason::NonFinite);
        assert_eq!(check(|w| w.tensors[0].shape = vec![3, 3]), Reason::InconsistentSizes);
        assert_eq!(check(|w| w.tensors[1].name = "a.weight".into()), Reason::InconsistentSizes);
        assert_eq!(check(|w| w.tensors[1].shape = vec![u32::MAX, u32::MAX, u32::MAX]), Reason::TooLong);
    }

    #[test]
    fn weights_move_between_var_stores() {
        let make = |seed: i64| {
            tch::manual_seed(seed);
            let vs = tch::nn::VarStore::new(tch::Device::Cpu);
            let _l = tch::nn::linear(vs.root() / "l", 4, 3, Default::default());
            vs
        };
        let src = make(1);
        let mut dst = make(2);
        let w = Weights::from_var_store(9, 5, &src).unwrap();
        assert_eq!(w.tensors.len(), 2);
        let mut forged = w.clone();
        forged.tensors[1].shape = vec![4, 3];
        forged.tensors[1].data = vec![7.0; 12];
        forged.tensors[0].data = vec![7.0; 3];
        // The bias fits, the weight does not: nothing is copied, not even the bias.
        let before: Vec<_> = dst.variables().into_iter().map(|(n, t)| (n, t.copy())).collect();
        assert!(matches!(forged.load_into(&mut dst), Err(WeightsError::Mismatch { .. })));
        for (name, t) in &before {
            assert!(t.equal(&dst.variables()[name]), "{name} was overwritten by weights that do not fit");
        }
        assert_eq!(w.tensors.iter().map(|t| t.name.as_str()).collect::<Vec<_>>(), ["l.bias", "l.weight"]);
        w.load_into(&mut dst).unwrap();
        for (name, t) in src.variables() {
            assert!(t.equal(&dst.variables()[&name]), "{name}");
        }
    }

    #[test]
    fn epochs_only_move_up_and_versions_a_bounded_step() {
        use Succession::*;
        let w = |epoch, version| Weights { epoch, version, tensors: Vec::new() };
        assert_eq!(w(9, 5).succession(None, 10), Newer);
        assert_eq!(w(9, 5).succession(Some((9, 4)), 10), Newer);
        assert_eq!(w(9, 14).succession(Some((9, 4)), 10), Newer);
        assert_eq!(w(9, 15).succession(Some((9, 4)), 10), TooFarAhead);
        assert_eq!(w(9, u64::MAX).succession(Some((9, 4)), 10), TooFarAhead);
        assert_eq!(w(9, 4).succession(Some((9, 4)), 10), NotNewer);
        assert_eq!(w(9, 0).succession(Some((9, 4)), 10), NotNewer);
        // A resumed learner (higher epoch) may restart below; an older epoch never comes back.
        assert_eq!(w(10, 0).succession(Some((9, 4)), 10), Newer);
        assert_eq!(w(8, 50).succession(Some((9, 4)), 10), OlderEpoch);
    }

    #[test]
    fn model_fit_is_checked_after_decoding() {
        let fit = ModelFit { feature_dim: F, context: 2, recurrent: None };
        let plain = rollout(StoredPrecision::F32);
        let fit_reason = |edit: &dyn Fn(&mut Rollout), fit: &ModelFit| {
            let mut r = plain.clone();
            edit(&mut r);
            r.check_fit(fit).err().map(|e| e.reason)
        };
        let recurrent_fit = ModelFit { recurrent: Some(vec![2, 3]), ..fit.clone() };
        assert_eq!(fit_reason(&|r| r.recurrent = None, &fit), None);
        // A longer prefix (an actor with a larger memory) fits; a shorter one only from the episode start.
        assert_eq!(fit_reason(&|r| r.recurrent = None, &ModelFit { context: 1, ..fit.clone() }), None);
        assert_eq!(fit_reason(&|r| r.recurrent = None, &ModelFit { context: 5, ..fit.clone() }), None);
        let short = |r: &mut Rollout| {
            r.recurrent = None;
            r.starts_episode = false;
        };
        assert_eq!(fit_reason(&short, &ModelFit { context: 5, ..fit.clone() }), Some(Reason::ModelMismatch));
        assert_eq!(fit_reason(&|_| {}, &recurrent_fit), None);
        assert_eq!(fit_reason(&|_| {}, &fit), Some(Reason::ModelMismatch));
        assert_eq!(fit_reason(&|r| r.recurrent = None, &recurrent_fit), Some(Reason::ModelMismatch));
        let other_shape = ModelFit { recurrent: Some(vec![3, 2]), ..fit.clone() };
        assert_eq!(fit_reason(&|_| {}, &other_shape), Some(Reason::ModelMismatch));
        let e = plain.check_fit(&ModelFit { feature_dim: F + 1, ..recurrent_fit }).unwrap_err();
        assert_eq!(e.reason, Reason::ModelMismatch);
        assert!(e.to_string().contains("same `[model]` config"), "{e}");
    }

    #[test]
    fn run_ids_must_fit_a_key_chunk() {
        assert!(check_run_id("quick__omt__0__20261214T031300").is_ok());
        for bad in ["", "a/b", "a*", "a b", "$x"] {
            assert!(check_run_id(bad).is_err(), "{bad}");
        }
        assert_eq!(keys::rollout("r", 3), "omt/r/rollout/3");
        assert_eq!(keys::weights_latest("r"), "omt/r/weights/latest");
        assert_ne!(keys::heartbeat("r"), keys::stats("r", 0), "access control tells them apart");
        assert_eq!(keys::stats("r", 12), "omt/r/stats/12");
        assert_eq!(keys::actor_of(&keys::stats("r", 12)), Some(12));
        assert_eq!(keys::actor_of(&keys::rollout("r", 0)), Some(0));
        for other in [
            "omt/r/stats/07",
            "omt/r/stats/+7",
            "omt/r/stats/x",
            "omt/r/stats",
            "7",
            "omt/r/rollout/4294967296",
        ] {
            assert_eq!(keys::actor_of(other), None, "{other}");
        }
    }

    #[test]
    fn reason_labels_are_unique() {
        let labels: HashSet<_> = Reason::ALL.iter().map(|r| r.label()).collect();
        assert_eq!(labels.len(), Reason::ALL.len());
    }
}

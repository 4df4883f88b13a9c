//! `omt-learner figure`: the paper's two pictures of behaviour, drawn with omt's own raster tools.
//!
//! - `trajectory` (the paper's Fig. 3): the top-down map of one evaluation episode with the path of
//!   each method in its own colour, the start marked, the target objects outlined, every visited cell
//!   shaded by how often the methods stood on it, and a legend with each method's steps and outcome.
//! - `attention` (the paper's Fig. 1a): the decoder's attention over the memory slots at each step of
//!   one episode of an omt checkpoint, as a heat map (x: step, y: slot age, 0 newest), with the actions
//!   under the columns and the outcome in the title.
//!
//! The episode is one of the evaluation's: the same (seed, room, target, rank) gives the same start
//! and the same per-episode action RNG as `omt-learner eval`, so a figure shows an episode of
//! `episodes.jsonl` (the `rank` field) unless `--start` overrides the start.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use omt_common::config::Config;
use omt_common::model::Model;
use omt_common::objects::{object_id, ObjectId, OBJECT_NAMES};
use omt_sim::dataset::{Dataset, RoomData};
use omt_sim::image::Image;
use omt_sim::map::{draw_map, map_pixel, PX_PER_CELL};
use omt_sim::scene::Scene;
use omt_sim::task::TaskConfig;
use omt_sim::world::{AgentState, World};
use serde::Serialize;

use crate::eval::episodes::{run_episodes, ActPolicy, EpisodeSpec, EpisodeTrace};
use crate::eval::metrics::EpisodeRecord;
use crate::eval::policy::PolicySource;
use crate::eval::{eval_task, load_policy};

/// A method of a figure: a legend label and where its network comes from (the `--method
/// [LABEL=]SOURCE` of `omt-learner figure`; a method of the tables is [`crate::eval::tables::Method`]).
#[derive(Clone, Debug, PartialEq)]
pub struct LabelledPolicy {
    /// Legend name.
    pub label: String,
    /// Checkpoint or fresh network.
    pub source: PolicySource,
}

impl LabelledPolicy {
    /// Parses `LABEL=SOURCE` or `SOURCE` (a checkpoint file, a run folder, or a model kind such as
    /// `random`); without a label the source's default label is used.
    pub fn parse(text: &str) -> LabelledPolicy {
        match text.split_once('=') {
            Some((label, source)) if !label.is_empty() && !label.contains('/') => {
                LabelledPolicy { label: label.to_owned(), source: PolicySource::parse(source) }
            }
            _ => {
                let source = PolicySource::parse(text);
                LabelledPolicy { label: source.default_label(), source }
            }
        }
    }

    /// [`LabelledPolicy::parse`] as a command-line value parser (it accepts every text).
    pub fn from_arg(text: &str) -> Result<LabelledPolicy, std::convert::Infallible> {
        Ok(LabelledPolicy::parse(text))
    }
}

/// Which episode a figure shows, and how it is acted (the figure commands' episode options).
#[derive(Clone, Debug, PartialEq, clap::Args)]
pub struct EpisodeChoice {
    /// The room, for example FloorPlan22 (or --pick-from).
    #[arg(long, required_unless_present = "pick_from")]
    pub scene: Option<String>,
    /// The target, for example Toaster (or --pick-from).
    #[arg(long, required_unless_present = "pick_from")]
    pub target: Option<String>,
    /// Choose the episode by a stated rule from an evaluation's `episodes.jsonl`: of its successful
    /// episodes that start at least --min-d-star actions from the target, the one of median length
    /// (the shorter middle one of an even count; equal lengths by file order). Sets the room, target and
    /// rank, and the seed, sampling and dropout of that evaluation (its `summary.json` beside the file),
    /// so the figure replays that episode; evaluate the same checkpoint on the room (`omt-learner eval
    /// --out`) first.
    #[arg(long, conflicts_with_all = ["scene", "target", "start", "rank", "seed", "greedy", "dropout"])]
    pub pick_from: Option<PathBuf>,
    /// The shortest distance (actions) an episode --pick-from chooses must start from.
    #[arg(long, default_value_t = 5)]
    pub min_d_star: u32,
    /// Start state index (default: the evaluation's episode --rank of this room and target).
    #[arg(long)]
    pub start: Option<usize>,
    /// Which of the evaluation's episodes of this (room, target): its `rank` in episodes.jsonl.
    #[arg(long, default_value_t = 0)]
    pub rank: usize,
    /// The evaluation seed (starts and action sampling).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Take the most likely action instead of sampling.
    #[arg(long)]
    pub greedy: bool,
    /// Keep dropout on while acting.
    #[arg(long)]
    pub dropout: bool,
    /// A config for the dataset folder and the episode cap.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The dataset folder.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
}

/// The episode --pick-from chose, and from what.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Picked {
    /// The `episodes.jsonl` it was chosen from.
    pub from: PathBuf,
    /// The rule, in words.
    pub rule: String,
    /// Episodes the rule chose among (successes with d* >= the minimum).
    pub candidates: usize,
    /// The chosen episode's `index` in the file.
    pub index: u64,
    /// Its length in the evaluation.
    pub length: u64,
}

/// The fields of an `episodes.jsonl` line the rule reads.
#[derive(serde::Deserialize)]
struct EvalEpisode {
    index: u64,
    scene: String,
    target: String,
    rank: usize,
    d_star: u32,
    length: u64,
    success: bool,
}

/// The evaluation settings that make an episode replay the same (its `summary.json`).
#[derive(serde::Deserialize)]
struct EvalSettings {
    seed: u64,
    sampling: String,
    dropout: bool,
}

impl EpisodeChoice {
    /// The choice with the room, target and rank filled in: as given, or by the --pick-from rule.
    pub fn resolve(&self) -> Result<(EpisodeChoice, Option<Picked>)> {
        let Some(path) = &self.pick_from else {
            return Ok((self.clone(), None));
        };
        let text = std::fs::read_to_string(path).with_context(|| {
            format!(
                "--pick-from {}: cannot read it (fix: `omt-learner eval --out DIR`, then DIR/episodes.jsonl)",
                path.display()
            )
        })?;
        let mut candidates = Vec::new();
        for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let e: EvalEpisode = serde_json::from_str(line).with_context(|| {
                format!("--pick-from {} line {}: not an evaluation episode line", path.display(), i + 1)
            })?;
            if e.success && e.d_star >= self.min_d_star {
                candidates.push(e);
            }
        }
        if candidates.is_empty() {
            bail!(
                "--pick-from {}: no successful episode starts {} or more actions from its target (fix: a lower --min-d-star, more evaluation episodes, or a better checkpoint)",
                path.display(),
                self.min_d_star
            );
        }
        candidates.sort_by_key(|e| (e.length, e.index));
        let chosen = &candidates[(candidates.len() - 1) / 2];
        let summary = path.with_file_name("summary.json");
        let settings: EvalSettings = std::fs::read_to_string(&summary)
            .map_err(anyhow::Error::from)
            .and_then(|t| Ok(serde_json::from_str(&t)?))
            .with_context(|| {
                format!(
                    "--pick-from: the evaluation's {} (its seed, sampling and dropout) is missing or unreadable",
                    summary.display()
                )
            })?;
        let choice = EpisodeChoice {
            scene: Some(chosen.scene.clone()),
            target: Some(chosen.target.clone()),
            start: None,
            rank: chosen.rank,
            seed: settings.seed,
            greedy: settings.sampling == crate::eval::GREEDY,
            dropout: settings.dropout,
            pick_from: None,
            ..self.clone()
        };
        let picked = Picked {
            from: path.clone(),
            rule: format!(
                "the median-length success among episodes with d* >= {} (shorter middle one; ties by index)",
                self.min_d_star
            ),
            candidates: candidates.len(),
            index: chosen.index,
            length: chosen.length,
        };
        Ok((choice, Some(picked)))
    }

    fn scene_name(&self) -> &str {
        self.scene.as_deref().unwrap_or_default()
    }

    fn target_name(&self) -> &str {
        self.target.as_deref().unwrap_or_default()
    }
}

/// What a figure command drew (printed as JSON).
#[derive(Clone, Debug, Serialize)]
pub struct FigureReport {
    /// The PNG.
    pub path: PathBuf,
    /// Its width in pixels.
    pub width: usize,
    /// Its height in pixels.
    pub height: usize,
    /// The episode of each method, in legend order.
    pub episodes: Vec<(String, EpisodeRecord)>,
    /// How --pick-from chose the episode, when it did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub picked: Option<Picked>,
}

/// The figures (`omt-learner figure`'s subcommands).
#[derive(Clone, Debug, PartialEq, clap::Subcommand)]
pub enum FigureArgs {
    /// The paper's Fig. 3: one episode's map with the trajectory of each --method.
    Trajectory {
        /// A method: `[LABEL=]SOURCE`, SOURCE a checkpoint file, a run folder or a model kind (random);
        /// repeat for several (the legend's order).
        #[arg(long = "method", required = true, value_parser = LabelledPolicy::from_arg)]
        methods: Vec<LabelledPolicy>,
        #[command(flatten)]
        episode: EpisodeChoice,
        /// Output PNG.
        #[arg(long, default_value = "trajectory.png")]
        out: PathBuf,
    },
    /// The paper's Fig. 1a: the decoder's attention over memory slots along one episode (omt networks).
    Attention {
        /// The method: `[LABEL=]SOURCE`, SOURCE an omt checkpoint file or run folder (or `omt` for an
        /// untrained one).
        #[arg(long, value_parser = LabelledPolicy::from_arg)]
        method: LabelledPolicy,
        #[command(flatten)]
        episode: EpisodeChoice,
        /// Output PNG (the attention values go beside it as .json).
        #[arg(long, default_value = "attention.png")]
        out: PathBuf,
    },
}

/// Draws the figure and prints its report as one JSON line.
pub fn run(args: FigureArgs) -> Result<()> {
    tch::set_num_threads(1);
    let report = match &args {
        FigureArgs::Trajectory { methods, episode, out } => {
            let (episode, picked) = episode.resolve()?;
            FigureReport { picked, ..trajectory(methods, &episode, out)? }
        }
        FigureArgs::Attention { method, episode, out } => {
            let (episode, picked) = episode.resolve()?;
            FigureReport { picked, ..attention(method, &episode, out)? }
        }
    };
    omt_common::cli::out(format_args!("{}\n", serde_json::to_string(&report)?))?;
    Ok(())
}

/// One network and the episode it is shown on.
struct Acted {
    label: String,
    trace: EpisodeTrace,
    model: Model,
}

/// Plays the chosen episode with each method; returns the room's dataset and the traces.
fn play(
    methods: &[LabelledPolicy],
    choice: &EpisodeChoice,
    attention: bool,
) -> Result<(Arc<Dataset>, Vec<Acted>)> {
    if methods.is_empty() {
        bail!("no --method given: pass at least one (a checkpoint, a run folder or random, optionally LABEL=...)");
    }
    let config = choice
        .config
        .as_deref()
        .map(|p| Config::load(p).with_context(|| format!("--config {}", p.display())))
        .transpose()?;
    let scenes = crate::eval::resolve_scenes(&[choice.scene_name().to_owned()])?;
    if scenes.len() != 1 {
        bail!("--scene {}: name one room, for example FloorPlan22", choice.scene_name());
    }
    let target = object_id(choice.target_name()).with_context(|| {
        format!("unknown --target {:?}: use an object name such as Toaster or Sink", choice.target_name())
    })?;
    let mut out = Vec::new();
    let mut room_data: Option<Arc<Dataset>> = None;
    for m in methods {
        let crate::eval::LoadedPolicy { model, config: cfg, dataset, .. } = load_policy(
            &m.source,
            config.clone(),
            choice.dataset.as_deref(),
            &scenes,
            choice.seed,
            tch::Device::Cpu,
        )
        .with_context(|| format!("method {}", m.label))?;
        let task = eval_task(&cfg, &dataset).with_context(|| format!("method {}", m.label))?;
        let spec = episode_spec(&dataset, &task, target, choice)?;
        if attention && !model.has_attention() {
            bail!(
                "method {} is a {} network, which has no Transformer attention: pass an omt checkpoint (omt or an ablation other than omt-no-transformer)",
                m.label,
                cfg.model.kind
            );
        }
        let policy = ActPolicy { envs: 1, greedy: choice.greedy, dropout: choice.dropout, seed: choice.seed };
        let mut traces = Vec::new();
        run_episodes(&model, &dataset, &task, &[spec], policy, true, |t| {
            traces.push(t);
            Ok(())
        })?;
        let trace = traces.pop().context("the episode ran")?;
        out.push(Acted { label: m.label.clone(), trace, model });
        room_data.get_or_insert(dataset);
    }
    Ok((room_data.context("a dataset")?, out))
}

/// The episode `choice` names in the one room of `dataset`: from `--start`, or the evaluation's
/// episode `--rank` of (seed, room, target).
fn episode_spec(
    dataset: &Dataset,
    task: &TaskConfig,
    target: ObjectId,
    choice: &EpisodeChoice,
) -> Result<EpisodeSpec> {
    let room = dataset.rooms[0].clone();
    if !room.meta.targets.iter().any(|t| t == choice.target_name()) {
        bail!(
            "--target {} has no goal states in {}: pick one of {}",
            choice.target_name(),
            room.meta.scene,
            room.meta.targets.join(", ")
        );
    }
    match choice.start {
        Some(start) => {
            let row = room.goal_row(target).context("the target's goal row")?;
            let d = *row.get(start).with_context(|| {
                format!("--start {start} is outside {}'s {} states", room.meta.scene, row.len())
            })?;
            if d < 0 {
                bail!("--start {start}: the target cannot be reached from it; pick another start");
            }
            Ok(EpisodeSpec { index: 0, room: 0, target, rank: choice.rank, start, d_star: d as u32 })
        }
        None => {
            let list = crate::eval::episodes::episode_list(
                dataset,
                &[(0, target)],
                choice.rank + 1,
                choice.seed,
                task,
            )?;
            list.into_iter().last().context("an episode")
        }
    }
}

const PALETTE: [[u8; 3]; 6] =
    [[255, 210, 0], [0, 200, 255], [255, 90, 60], [120, 255, 120], [230, 120, 255], [255, 255, 255]];

fn blend(im: &mut Image, x0: i64, y0: i64, x1: i64, y1: i64, c: [u8; 3], alpha: f32) {
    for y in y0.max(0)..y1.min(im.height as i64) {
        for x in x0.max(0)..x1.min(im.width as i64) {
            let k = (y as usize * im.width + x as usize) * 3;
            for (ch, &v) in c.iter().enumerate() {
                let old = f32::from(im.data[k + ch]);
                im.data[k + ch] = (old + (f32::from(v) - old) * alpha).round() as u8;
            }
        }
    }
}

/// A copy of `im` on a larger canvas (extra rows below, at least `width` wide).
fn extend(im: &Image, width: usize, extra_rows: usize, bg: [u8; 3]) -> Image {
    let w = im.width.max(width);
    let mut out = Image::new(w, im.height + extra_rows, bg);
    for y in 0..im.height {
        let src = &im.data[y * im.width * 3..(y + 1) * im.width * 3];
        out.data[y * w * 3..y * w * 3 + im.width * 3].copy_from_slice(src);
    }
    out
}

fn outcome(r: &EpisodeRecord) -> String {
    if r.success {
        "SUCCESS".to_owned()
    } else if r.actions.last() == Some(&8) {
        "FAILED (DONE TOO EARLY)".to_owned()
    } else {
        "FAILED (STEP CAP)".to_owned()
    }
}

/// The room's geometry, regenerated from its name and the dataset's seed, checked against the file.
fn room_geometry(dataset: &Dataset) -> Result<(Scene, World)> {
    let room = &dataset.rooms[0];
    if !room.meta.key.generator.starts_with("omt-sim generator") {
        bail!(
            "{} was made by {:?}, not by omt-sim's generator: the trajectory map needs the room's geometry (use rooms built with `omt-sim build`)",
            room.meta.scene,
            room.meta.key.generator
        );
    }
    let scene = omt_sim::scene::generate(&room.meta.scene, room.meta.key.scene_seed)?;
    let world = World::new(&scene);
    if world.num_states() != room.num_states() || room.states.iter().any(|s| world.index(s).is_none()) {
        bail!(
            "{}: the regenerated room does not match its dataset file (another generator version); rebuild it with `omt-sim build --scenes {}`",
            room.meta.scene,
            room.meta.scene
        );
    }
    Ok((scene, world))
}

/// Fig. 3: the map with every method's trajectory.
pub fn trajectory(methods: &[LabelledPolicy], choice: &EpisodeChoice, out: &Path) -> Result<FigureReport> {
    let (dataset, acted) = play(methods, choice, false)?;
    let room = dataset.rooms[0].clone();
    let (scene, world) = room_geometry(&dataset)?;
    let target = object_id(choice.target_name()).unwrap_or(0);
    let mut im = draw_map(&scene, &world, &[], &[target]);
    shade_visits(&mut im, &scene, &room, &acted);
    draw_paths(&mut im, &scene, &room, &acted);
    let canvas = with_legend(&im, &acted, target);
    canvas.save_png(out)?;
    Ok(FigureReport {
        path: out.to_owned(),
        width: canvas.width,
        height: canvas.height,
        episodes: acted.into_iter().map(|a| (a.label, a.trace.record)).collect(),
        picked: None,
    })
}

/// The pixel of state `s`'s cell centre on the map of `scene`, moved by `offset` both ways.
fn map_point(scene: &Scene, s: &AgentState, offset: i64) -> (i64, i64) {
    let (cx, cz) = Scene::cell_centre(s.x, s.z);
    let (x, y) = map_pixel(scene, cx, cz);
    (x + offset, y + offset)
}

/// Shades each cell by the steps all methods spent in it: a cell seen by more steps is shaded more.
fn shade_visits(im: &mut Image, scene: &Scene, room: &RoomData, acted: &[Acted]) {
    let mut visits: std::collections::BTreeMap<(i32, i32), usize> = Default::default();
    for a in acted {
        for &s in &a.trace.states {
            let st = room.states[s];
            *visits.entry((st.x, st.z)).or_default() += 1;
        }
    }
    let most = visits.values().copied().max().unwrap_or(1) as f32;
    for (&(i, j), &n) in &visits {
        let (cx, cz) = Scene::cell_centre(i, j);
        let (x, y) = map_pixel(scene, cx, cz);
        let half = PX_PER_CELL / 2 - 2;
        blend(im, x - half, y - half, x + half, y + half, [70, 90, 220], 0.1 + 0.5 * n as f32 / most);
    }
}

/// Each method's path in its colour, ending in a square (success) or a cross, and the start marked
/// with its heading.
fn draw_paths(im: &mut Image, scene: &Scene, room: &RoomData, acted: &[Acted]) {
    let n = acted.len() as i64;
    for (k, a) in acted.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        // Paths side by side, so that methods walking the same cells stay visible.
        let offset = (k as i64 - (n - 1) / 2) * 5;
        let states: Vec<AgentState> = a.trace.states.iter().map(|&s| room.states[s]).collect();
        for pair in states.windows(2) {
            let (p, q) = (map_point(scene, &pair[0], offset), map_point(scene, &pair[1], offset));
            im.line(p.0, p.1, q.0, q.1, 3, c);
        }
        if let Some(last) = states.last() {
            let (x, y) = map_point(scene, last, offset);
            if a.trace.record.success {
                im.fill(x - 6, y - 6, x + 7, y + 7, c);
            } else {
                im.line(x - 7, y - 7, x + 7, y + 7, 3, c);
                im.line(x - 7, y + 7, x + 7, y - 7, 3, c);
            }
        }
    }
    let start = room.states[acted[0].trace.states[0]];
    let (sx, sy) = map_point(scene, &start, 0);
    im.fill(sx - 9, sy - 9, sx + 10, sy + 10, [0, 90, 255]);
    let (dx, dz) = AgentState::delta(start.heading);
    im.line(sx, sy, sx + dx as i64 * 18, sy - dz as i64 * 18, 3, [0, 90, 255]);
    im.label(sx + 12, sy - 14, "START", 2, [255, 255, 255], [0, 60, 200]);
}

/// The map with a legend below: the episode, and each method's colour, length and outcome.
fn with_legend(im: &Image, acted: &[Acted], target: ObjectId) -> Image {
    let line_h = 20usize;
    let mut canvas = extend(im, 640, 12 + line_h * (acted.len() + 1), [20, 20, 24]);
    let base = im.height as i64 + 6;
    let r0 = &acted[0].trace.record;
    let head = format!(
        "TARGET {} FROM {}, SHORTEST PATH {} STEPS",
        OBJECT_NAMES[target as usize], r0.start_label, r0.d_star
    );
    canvas.text(12, base, &head, 2, [230, 230, 230]);
    for (k, a) in acted.iter().enumerate() {
        let y = base + ((k + 1) * line_h) as i64;
        let c = PALETTE[k % PALETTE.len()];
        canvas.fill(12, y, 40, y + 12, c);
        let r = &a.trace.record;
        let plural = if r.length == 1 { "" } else { "S" };
        canvas.text(48, y, &format!("{}: {} STEP{plural}, {}", a.label, r.length, outcome(r)), 2, c);
    }
    canvas
}

/// A dark-blue-to-yellow ramp for values in [0, 1].
fn heat(v: f32) -> [u8; 3] {
    let v = v.clamp(0.0, 1.0);
    let stops = [[20.0, 20.0, 70.0], [30.0, 120.0, 140.0], [120.0, 200.0, 80.0], [250.0, 230.0, 40.0]];
    let x = v * (stops.len() - 1) as f32;
    let i = (x.floor() as usize).min(stops.len() - 2);
    let f = x - i as f32;
    let mix = |a: f32, b: f32| (a + (b - a) * f).round() as u8;
    [mix(stops[i][0], stops[i + 1][0]), mix(stops[i][1], stops[i + 1][1]), mix(stops[i][2], stops[i + 1][2])]
}

/// Pixel sizes of the attention figure: cell width and height, and the image size, for `steps`
/// columns and `slots` rows.
pub fn attention_layout(steps: usize, slots: usize) -> (usize, usize, usize, usize) {
    let cw = (1200 / steps.max(1)).clamp(4, 24);
    let ch = (320 / slots.max(1)).clamp(8, 40);
    let (left, right, top, bottom) = (ATTENTION_LEFT as usize, 70, ATTENTION_TOP as usize, 64);
    // At least wide enough for the title and the action legend.
    (cw, ch, (left + steps * cw + right).max(640), top + slots * ch + bottom)
}

/// Fig. 1a: the decoder's attention over the memory slots along one episode.
pub fn attention(method: &LabelledPolicy, choice: &EpisodeChoice, out: &Path) -> Result<FigureReport> {
    let (_, mut acted) = play(std::slice::from_ref(method), choice, true)?;
    let a = acted.pop().context("the episode ran")?;
    let slots = a.model.config().memory;
    let att = &a.trace.attention;
    let steps = att.len();
    if steps == 0 || att.iter().any(|row| row.len() != slots) {
        bail!("the network returned no attention of {slots} slots per step");
    }
    let layout = attention_layout(steps, slots);
    let (_, _, w, h) = layout;
    let mut im = Image::new(w, h, [250, 250, 250]);
    let r = &a.trace.record;
    let title = format!(
        "{} {} {}: {} IN {} STEPS, SHORTEST PATH {}",
        a.label,
        r.scene,
        r.target,
        outcome(r),
        r.length,
        r.d_star
    );
    im.text(8, 8, &title, 2, [20, 20, 20]);
    im.text(8, 28, "ATTENTION OVER MEMORY SLOTS (ROW: SLOT AGE, 0 = NEWEST; GREY: EMPTY)", 1, [60, 60, 60]);
    draw_attention_grid(&mut im, att, slots, layout);
    draw_step_axis(&mut im, &r.actions, slots, layout);
    draw_colour_bar(&mut im, steps, slots, layout);
    im.save_png(out)?;
    let json = out.with_extension("json");
    let data = serde_json::json!({ "record": r, "slots": slots, "attention": att });
    std::fs::write(&json, serde_json::to_string(&data)?)
        .with_context(|| format!("writing {}", json.display()))?;
    Ok(FigureReport {
        path: out.to_owned(),
        width: im.width,
        height: im.height,
        episodes: vec![(a.label, a.trace.record)],
        picked: None,
    })
}

/// The left and top margins of the attention figure, in pixels.
const ATTENTION_LEFT: i64 = 70;
const ATTENTION_TOP: i64 = 56;

/// One cell per (step, slot), coloured by its weight (grey where the slot is older than the episode),
/// and the slot ages on the left.
fn draw_attention_grid(im: &mut Image, att: &[Vec<f32>], slots: usize, layout: (usize, usize, usize, usize)) {
    let (cw, ch, _, _) = layout;
    let (left, top) = (ATTENTION_LEFT, ATTENTION_TOP);
    for (step, row) in att.iter().enumerate() {
        for (slot, &v) in row.iter().enumerate() {
            let x = left + (step * cw) as i64;
            let y = top + (slot * ch) as i64;
            // A slot older than the episode is padding: masked, its weight 0.
            let c = if slot > step { [200, 200, 200] } else { heat(v) };
            im.fill(x, y, x + cw as i64, y + ch as i64, c);
        }
    }
    for slot in 0..slots {
        if slots <= 16 || slot % 4 == 0 {
            let y = top + (slot * ch + ch / 2) as i64 - 3;
            im.text(
                left - 8 - Image::text_width(&slot.to_string(), 1),
                y,
                &slot.to_string(),
                1,
                [20, 20, 20],
            );
        }
    }
}

/// The action of each step under its column, a tick every 10 steps, and the action legend.
fn draw_step_axis(im: &mut Image, actions: &[u8], slots: usize, layout: (usize, usize, usize, usize)) {
    let (cw, ch, _, _) = layout;
    let left = ATTENTION_LEFT;
    let grid_bottom = ATTENTION_TOP + (slots * ch) as i64;
    // The action of each step under its column (reference order: 0 MoveAhead .. 8 Done).
    for (step, &act) in actions.iter().enumerate() {
        let x = left + (step * cw) as i64;
        if cw >= 5 {
            im.text(x + (cw as i64 - 3) / 2, grid_bottom + 4, &act.to_string(), 1, [20, 20, 20]);
        }
        if step % 10 == 0 {
            im.fill(x, grid_bottom + 12, x + 1, grid_bottom + 18, [20, 20, 20]);
            im.text(x, grid_bottom + 20, &step.to_string(), 1, [20, 20, 20]);
        }
    }
    im.text(
        left,
        grid_bottom + 34,
        "ACTIONS: 0 AHEAD 1 ROTATE R 2 ROTATE L 3 BACK 4 UP 5 DOWN 6 RIGHT 7 LEFT 8 DONE, X: STEP",
        1,
        [60, 60, 60],
    );
}

/// The colour bar right of the grid: 0 at the bottom, 1 at the top.
fn draw_colour_bar(im: &mut Image, steps: usize, slots: usize, layout: (usize, usize, usize, usize)) {
    let (cw, ch, _, _) = layout;
    let top = ATTENTION_TOP;
    let grid_bottom = top + (slots * ch) as i64;
    let bx = ATTENTION_LEFT + (steps * cw) as i64 + 20;
    for y in 0..(slots * ch) as i64 {
        let v = 1.0 - y as f32 / (slots * ch) as f32;
        im.fill(bx, top + y, bx + 14, top + y + 1, heat(v));
    }
    im.text(bx + 18, top, "1", 1, [20, 20, 20]);
    im.text(bx + 18, grid_bottom - 6, "0", 1, [20, 20, 20]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_parse_with_and_without_labels() {
        let m = LabelledPolicy::parse("OMT-4=runs/a/ckpt.safetensors");
        assert_eq!(m.label, "OMT-4");
        assert_eq!(m.source, PolicySource::Checkpoint("runs/a/ckpt.safetensors".into()));
        assert_eq!(LabelledPolicy::parse("random").label, "random");
        let path = LabelledPolicy::parse("runs/x=y/ckpt.safetensors");
        assert_eq!(
            path.source,
            PolicySource::Checkpoint("runs/x=y/ckpt.safetensors".into()),
            "a path with = stays a path"
        );
    }

    #[test]
    fn the_heat_ramp_runs_from_dark_to_bright() {
        let lum = |c: [u8; 3]| c.iter().map(|&v| v as u32).sum::<u32>();
        assert!(lum(heat(0.0)) < lum(heat(0.5)) && lum(heat(0.5)) < lum(heat(1.0)));
        assert_eq!(heat(-1.0), heat(0.0));
        assert_eq!(heat(2.0), heat(1.0));
    }

    #[test]
    fn attention_layout_fits_long_and_short_episodes() {
        let (cw, ch, w, h) = attention_layout(300, 32);
        assert_eq!((cw, ch), (4, 10));
        assert_eq!((w, h), (70 + 1200 + 70, 56 + 320 + 64));
        let (cw, _, w, _) = attention_layout(10, 4);
        assert_eq!(cw, 24);
        assert_eq!(w, 640, "a short episode still fits its title");
    }
}

//! `omt-learner tables --report`: the tables of a campaign from the evaluations it has finished, without
//! training or evaluating anything. It reads the harness's layout under `--out` (`evals/<job>/summary.json`
//! with `episodes.jsonl` or `episodes.jsonl.gz`, `runs/<job>/config.toml`, `summary.json` and
//! `val.jsonl`), which is also the layout `deploy/medium_table.sh` commits under `docs/results/medium/`,
//! and writes:
//! - `tables.md` / `tables.json`: Tables I and II, each cell the mean over the finished training seeds
//!   with its standard error (over seeds where there are two or more; the evaluation's own standard
//!   error over its episodes, marked, where there is one), as a share of the oracle's too;
//! - the paired comparisons behind each of the paper's orderings: the difference of the means, its
//!   standard error over seeds (where both arms have two or more), and the evaluation-only standard error
//!   from the same episodes met by both (the harness gives every method the same seeded episodes), with a
//!   verdict that says which of the two the difference is beyond;
//! - `README.md`: the campaign's status (each job done, started or pending, with the command that
//!   resumes it) above the tables;
//! - `tables.png`: both tables as bars (SR and SPL per method with their standard errors, the paper's
//!   figures as ticks, the oracle's SPL as a dashed line);
//! - `val_curves.png`: val SR and SPL against frames from the runs' evaluations during training, one
//!   colour per method, the mean over seeds as a line and the range from the lowest to the highest seed
//!   shaded.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::plot::{bar_charts, line_charts, Band, Bar, BarGroup, BarPanel, Chart, Series};
use super::tables::{
    all_methods, mean_std, paper_result, run_name, table1_methods, Method, TablesArgs, ORACLE,
};
use crate::eval::EvalSummary;

/// The folder under `--out` of the evaluations on the second world's rooms (`omt-sim build --seed 1`).
pub const WORLD1: &str = "world1";

/// One finished (method, seed) job: its evaluation's overall SR and SPL and its episodes.
struct Job {
    seed: u64,
    /// Frames of the evaluated checkpoint (none for Random).
    frames: Option<u64>,
    sr: f64,
    spl: f64,
    /// (success 0/1, SPL in [0, 1]) by episode index.
    episodes: Vec<(f64, f64)>,
}

/// Mean and standard error of one figure of a method.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Estimate {
    /// Mean over the finished seeds, percent.
    pub mean: f64,
    /// Standard error, percent: over seeds where `seeds >= 2`, else the evaluation's over its episodes.
    pub se: f64,
    /// Finished training seeds.
    pub seeds: usize,
}

/// One method's row of the report.
#[derive(Clone, Debug, Serialize)]
pub struct ReportRow {
    /// [`Method::name`].
    pub method: String,
    /// The finished seeds.
    pub seeds: Vec<u64>,
    /// Per seed (SR %, SPL %).
    pub per_seed: Vec<(f64, f64)>,
    /// SR.
    pub sr: Estimate,
    /// SPL.
    pub spl: Estimate,
    /// The paper's (SR %, SPL %).
    pub paper: Option<(f64, f64)>,
    /// The fewest frames any of its seeds trained (none for Random): below the campaign's budget, the
    /// row is marked with it.
    pub frames: Option<u64>,
}

/// One job evaluated on the second world's eval rooms beside its main evaluation.
#[derive(Clone, Debug, Serialize)]
pub struct World1Row {
    /// `<method>__s<seed>`.
    pub job: String,
    /// SR and SPL on the main world's eval rooms (none when that evaluation is missing).
    pub main: Option<(f64, f64)>,
    /// SR and SPL on the second world's.
    pub world1: (f64, f64),
    /// Its episodes.
    pub episodes: usize,
}

/// One paired comparison `a - b` behind an ordering the paper reports (a above b).
#[derive(Clone, Debug, Serialize)]
pub struct Comparison {
    /// The arm the paper ranks higher.
    pub a: String,
    /// The arm the paper ranks lower.
    pub b: String,
    /// SR difference of the means, points.
    pub d_sr: f64,
    /// SPL difference of the means, points.
    pub d_spl: f64,
    /// Standard errors of `d_sr`, `d_spl` over training seeds (both arms with two or more seeds).
    pub seed_se: Option<(f64, f64)>,
    /// Standard errors of `d_sr`, `d_spl` from the evaluation alone (paired episodes of the seeds both
    /// arms finished).
    pub eval_se: Option<(f64, f64)>,
    /// The paper's SR and SPL differences.
    pub paper: Option<(f64, f64)>,
    /// What the difference is beyond (see [`verdict`]).
    pub verdict: String,
}

/// The state of one job.
#[derive(Clone, Debug, Serialize)]
pub struct Status {
    /// `<method>__s<seed>`.
    pub job: String,
    /// `done`, `started` or `pending`.
    pub state: String,
    /// Frames trained so far (done: the run's; started: its newest record's).
    pub frames: Option<u64>,
    /// SR and SPL of a done job.
    pub result: Option<(f64, f64)>,
    /// The commit of the binaries that trained and evaluated it, where recorded (`BINARIES_COMMIT`).
    pub binaries: Option<String>,
}

/// Everything `tables.json` holds.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// Table rows (methods with at least one finished seed).
    pub rows: Vec<ReportRow>,
    /// The oracle's SR and SPL on the same episodes.
    pub oracle: Option<(f64, f64)>,
    /// The paired comparisons.
    pub comparisons: Vec<Comparison>,
    /// Every job asked for.
    pub status: Vec<Status>,
    /// The jobs evaluated on the second world (`world1/evals/<job>/`).
    pub world1: Vec<World1Row>,
}

/// The orderings of the paper's tables, each as (higher, lower): Table I's chain Random < SP < Baseline
/// < Baseline-LSTM < OMT, OMT-4 against OMT-16 and OMT-32, and full OMT above each ablation at 4 and 32.
pub fn orderings() -> Vec<(Method, Method)> {
    use omt_common::model::ModelKind::*;
    let m = |kind, memory| Method { kind, memory };
    let mut v = vec![
        (m(Sp, 0), m(Random, 0)),
        (m(Baseline, 0), m(Sp, 0)),
        (m(BaselineLstm, 0), m(Baseline, 0)),
        (m(Omt, 4), m(BaselineLstm, 0)),
        (m(Omt, 4), m(Baseline, 0)),
        (m(Omt, 16), m(BaselineLstm, 0)),
        (m(Omt, 32), m(BaselineLstm, 0)),
        (m(Omt, 4), m(Omt, 16)),
        (m(Omt, 4), m(Omt, 32)),
    ];
    for memory in [4, 32] {
        for a in all_methods().into_iter().filter(|x| x.memory == memory && x.kind != Omt) {
            v.push((m(Omt, memory), a));
        }
    }
    v
}

/// Reads the episodes of an evaluation folder: `episodes.jsonl`, or the `episodes.jsonl.gz` the
/// campaign commits.
fn read_episodes(dir: &Path) -> Result<Vec<(f64, f64)>> {
    let plain = dir.join("episodes.jsonl");
    let gz = dir.join("episodes.jsonl.gz");
    let text = if plain.exists() {
        std::fs::read_to_string(&plain).with_context(|| format!("reading {}", plain.display()))?
    } else {
        let file = std::fs::File::open(&gz)
            .with_context(|| format!("{} has neither episodes.jsonl nor episodes.jsonl.gz", dir.display()))?;
        let mut s = String::new();
        flate2::read::GzDecoder::new(file)
            .read_to_string(&mut s)
            .with_context(|| format!("{} is not a whole gzip file (fix: copy it again)", gz.display()))?;
        s
    };
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let r: super::metrics::EpisodeRecord = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not an episode record", dir.display(), i + 1))?;
        if r.index != out.len() {
            bail!(
                "{} line {}: episode index {} out of order (fix: evaluate again)",
                dir.display(),
                i + 1,
                r.index
            );
        }
        out.push((f64::from(u8::from(r.success)), f64::from(r.spl)));
    }
    Ok(out)
}

/// The `summary.json` of an evaluation (or the oracle's) in `dir`, if there is one.
fn read_eval<T: serde::de::DeserializeOwned>(dir: &Path) -> Result<Option<T>> {
    let path = dir.join("summary.json");
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let e = serde_json::from_str(&text)
        .with_context(|| format!("{} is not an evaluation summary (fix: evaluate again)", path.display()))?;
    Ok(Some(e))
}

/// Mean and standard error of a list (NaN error for fewer than two values).
fn mean_se(xs: &[f64]) -> (f64, f64) {
    let (m, s) = mean_std(xs);
    if xs.len() < 2 {
        (m, f64::NAN)
    } else {
        (m, s / (xs.len() as f64).sqrt())
    }
}

fn estimate(jobs: &[Job], pick: impl Fn(&Job) -> f64, per_episode: impl Fn(&(f64, f64)) -> f64) -> Estimate {
    let values: Vec<f64> = jobs.iter().map(&pick).collect();
    let (mean, se) = if jobs.len() >= 2 {
        mean_se(&values)
    } else {
        let eps: Vec<f64> = jobs[0].episodes.iter().map(&per_episode).collect();
        (values[0], 100.0 * mean_se(&eps).1)
    };
    Estimate { mean, se, seeds: jobs.len() }
}

/// Paired evaluation-only standard errors of `a - b` (SR, SPL, points) over the seeds both finished.
fn paired_se(a: &[Job], b: &[Job]) -> Option<(f64, f64)> {
    let pairs: Vec<(&Job, &Job)> =
        a.iter().filter_map(|x| b.iter().find(|y| y.seed == x.seed).map(|y| (x, y))).collect();
    if pairs.is_empty() || pairs.iter().any(|(x, y)| x.episodes.len() != y.episodes.len()) {
        return None;
    }
    let se = |f: fn(&(f64, f64)) -> f64| {
        let var: f64 = pairs
            .iter()
            .map(|(x, y)| {
                let d: Vec<f64> = x.episodes.iter().zip(&y.episodes).map(|(p, q)| f(p) - f(q)).collect();
                (100.0 * mean_se(&d).1).powi(2)
            })
            .sum();
        var.sqrt() / pairs.len() as f64
    };
    Some((se(|p| p.0), se(|p| p.1)))
}

/// Which noise a difference `d` (points) is beyond: twice the seed standard error where it exists, else
/// twice the evaluation's.
pub fn verdict(d: f64, seed_se: Option<f64>, eval_se: Option<f64>) -> String {
    let dir = if d > 0.0 { "holds" } else { "reversed" };
    match (seed_se, eval_se) {
        (Some(s), _) if s.is_finite() => {
            if d.abs() > 2.0 * s {
                format!("{dir} beyond the seed spread")
            } else {
                "within the seed spread".into()
            }
        }
        (_, Some(e)) if e.is_finite() => {
            if d.abs() > 2.0 * e {
                format!("{dir} beyond the evaluation's noise (seed spread not yet measured)")
            } else {
                "within the evaluation's noise".into()
            }
        }
        _ => "-".into(),
    }
}

/// The newest `frames` of a started run (its summary, else the last line of its updates.jsonl).
fn started_frames(run_dir: &Path) -> Option<u64> {
    let from_summary = std::fs::read_to_string(run_dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["frames"].as_u64());
    from_summary.or_else(|| {
        let text = std::fs::read_to_string(run_dir.join("updates.jsonl")).ok()?;
        let last = text.lines().rev().find(|l| !l.trim().is_empty())?;
        serde_json::from_str::<serde_json::Value>(last).ok()?["frames"].as_u64()
    })
}

/// The jobs the report covers: `--jobs`, else every method with every seed (Random with one).
fn jobs_of(args: &TablesArgs) -> Vec<(Method, u64)> {
    if !args.jobs.is_empty() {
        return args.jobs.clone();
    }
    let methods = if args.methods.is_empty() { all_methods() } else { args.methods.clone() };
    methods
        .iter()
        .flat_map(|&m| {
            let seeds = if m.trains() { args.seeds.clone() } else { vec![args.seeds[0]] };
            seeds.into_iter().map(move |s| (m, s))
        })
        .collect()
}

/// Reads one job's evaluation under `args.out`: its status, and the job itself when it is done.
fn read_job(args: &TablesArgs, m: Method, seed: u64) -> Result<(Status, Option<Job>)> {
    let name = run_name(m, seed);
    let eval_dir = args.out.join("evals").join(&name);
    let run_dir = args.out.join("runs").join(&name);
    let binaries =
        std::fs::read_to_string(eval_dir.join("BINARIES_COMMIT")).ok().map(|s| s.trim().to_string());
    let Some(e) = read_eval::<EvalSummary>(&eval_dir)? else {
        let state = if run_dir.exists() { "started" } else { "pending" };
        let frames = started_frames(&run_dir);
        return Ok((Status { job: name, state: state.into(), frames, result: None, binaries }, None));
    };
    if e.seed != args.eval_seed || e.episodes_per_task != args.episodes {
        bail!(
            "{}: evaluated with seed {} and {} episodes per (room, target), not --eval-seed {} and \
             --episodes {}; the report would mix two evaluations (fix: pass the campaign's values)",
            eval_dir.display(),
            e.seed,
            e.episodes_per_task,
            args.eval_seed,
            args.episodes
        );
    }
    let episodes = read_episodes(&eval_dir)?;
    let (sr, spl) = (e.all.overall.sr.unwrap_or(f64::NAN), e.all.overall.spl.unwrap_or(f64::NAN));
    let status = Status {
        job: name,
        state: "done".into(),
        frames: e.checkpoint_frames,
        result: Some((sr, spl)),
        binaries,
    };
    Ok((status, Some(Job { seed, frames: e.checkpoint_frames, sr, spl, episodes })))
}

/// Builds the report from the evaluations under `args.out`.
pub fn build(args: &TablesArgs) -> Result<Report> {
    let jobs = jobs_of(args);
    let mut methods: Vec<Method> = Vec::new();
    let mut done: BTreeMap<String, Vec<Job>> = BTreeMap::new();
    let mut status = Vec::new();
    for &(m, seed) in &jobs {
        if !methods.contains(&m) {
            methods.push(m);
        }
        let (s, job) = read_job(args, m, seed)?;
        status.push(s);
        if let Some(j) = job {
            done.entry(m.name()).or_default().push(j);
        }
    }
    let mut rows = Vec::new();
    for &m in &methods {
        let Some(jobs) = done.get(&m.name()) else { continue };
        rows.push(ReportRow {
            method: m.name(),
            seeds: jobs.iter().map(|j| j.seed).collect(),
            per_seed: jobs.iter().map(|j| (j.sr, j.spl)).collect(),
            sr: estimate(jobs, |j| j.sr, |p| p.0),
            spl: estimate(jobs, |j| j.spl, |p| p.1),
            paper: paper_result(m),
            frames: jobs.iter().filter_map(|j| j.frames).min(),
        });
    }
    let oracle = read_eval::<super::oracle::OracleSummary>(&args.out.join("evals").join(ORACLE))?
        .map(|e| (e.all.overall.sr.unwrap_or(f64::NAN), e.all.overall.spl.unwrap_or(f64::NAN)));
    let comparisons = compare(&rows, &done);
    let mut world1 = Vec::new();
    for s in &status {
        let dir = args.out.join(WORLD1).join("evals").join(&s.job);
        if let Some(e) = read_eval::<EvalSummary>(&dir)? {
            let (sr, spl) = (e.all.overall.sr.unwrap_or(f64::NAN), e.all.overall.spl.unwrap_or(f64::NAN));
            world1.push(World1Row {
                job: s.job.clone(),
                main: s.result,
                world1: (sr, spl),
                episodes: e.episodes,
            });
        }
    }
    Ok(Report { rows, oracle, comparisons, status, world1 })
}

/// The paired comparisons of [`orderings`] whose two arms both have a finished seed.
fn compare(rows: &[ReportRow], done: &BTreeMap<String, Vec<Job>>) -> Vec<Comparison> {
    let mut comparisons = Vec::new();
    for (a, b) in orderings() {
        let (Some(ja), Some(jb)) = (done.get(&a.name()), done.get(&b.name())) else { continue };
        let row = |m: Method| rows.iter().find(|r| r.method == m.name());
        let (Some(ra), Some(rb)) = (row(a), row(b)) else { continue };
        let seed_se =
            (ja.len() >= 2 && jb.len() >= 2).then(|| (ra.sr.se.hypot(rb.sr.se), ra.spl.se.hypot(rb.spl.se)));
        let eval_se = paired_se(ja, jb);
        let (d_sr, d_spl) = (ra.sr.mean - rb.sr.mean, ra.spl.mean - rb.spl.mean);
        let paper = paper_result(a).zip(paper_result(b)).map(|(p, q)| (p.0 - q.0, p.1 - q.1));
        let sr_verdict = verdict(d_sr, seed_se.map(|s| s.0), eval_se.map(|s| s.0));
        let spl_verdict = verdict(d_spl, seed_se.map(|s| s.1), eval_se.map(|s| s.1));
        comparisons.push(Comparison {
            a: a.name(),
            b: b.name(),
            d_sr,
            d_spl,
            seed_se,
            eval_se,
            paper,
            verdict: format!("SR {sr_verdict}; SPL {spl_verdict}"),
        });
    }
    comparisons
}

fn display_name(name: &str) -> String {
    match Method::parse(name) {
        Ok(m) => super::tables::display_name(m),
        Err(_) => name.to_string(),
    }
}

fn cell(e: &Estimate) -> String {
    if !e.mean.is_finite() {
        return "-".into();
    }
    let mark = if e.seeds >= 2 { format!(" ({} seeds)", e.seeds) } else { " (1 seed)*".into() };
    if e.se.is_finite() {
        format!("{:.2} ± {:.2}{mark}", e.mean, e.se)
    } else {
        format!("{:.2}{mark}", e.mean)
    }
}

/// The mark of a row whose runs trained fewer frames than the campaign's budget.
fn short(trained: Option<u64>, budget: u64) -> String {
    match trained {
        Some(f) if f < budget => format!(" (at {:.2}M frames)", f as f64 / 1e6),
        _ => String::new(),
    }
}

fn pm(v: f64, se: Option<f64>) -> String {
    match se {
        Some(s) if s.is_finite() => format!("{v:+.2} ± {s:.2}"),
        _ => format!("{v:+.2}"),
    }
}

/// The tables, comparisons and status as markdown (`heading` above them).
pub fn markdown(report: &Report, args: &TablesArgs, frames: u64, resume: &str) -> String {
    let find = |m: Method| report.rows.iter().find(|r| r.method == m.name());
    let share = |v: f64, o: Option<f64>| match o {
        Some(o) if o > 0.0 && v.is_finite() => format!("{:.1}", 100.0 * v / o),
        _ => "-".into(),
    };
    let mut s = String::new();
    s.push_str(&format!(
        "Each trained run: {frames} frames from `{}`; every method evaluated on {} with {} seeded episodes per \
         (room, target), evaluation seed {} (the same episodes for every method). A cell is the mean over the \
         finished training seeds ± its standard error over those seeds; cells marked * have one seed, and their ± \
         is the evaluation's standard error over its episodes only (the spread between training seeds is \
         not in it). Paper: Fukushima et al. 2022, 25M frames, one seed.\n\n",
        args.config.display(),
        if args.scenes.is_empty() || args.scenes == ["eval"] { "the 20 eval rooms".to_string() } else { args.scenes.join(", ") },
        args.episodes,
        args.eval_seed,
    ));
    s.push_str("### Table I: unseen rooms, known objects\n\n");
    s.push_str("| Method | SR [%] | SPL [%] | SR of oracle [%] | SPL of oracle [%] | paper SR | paper SPL |\n|---|---|---|---|---|---|---|\n");
    let (osr, ospl) = (report.oracle.map(|o| o.0), report.oracle.map(|o| o.1));
    let paper = |p: Option<(f64, f64)>, sr: bool| {
        p.map_or("-".into(), |p| format!("{:.2}", if sr { p.0 } else { p.1 }))
    };
    for m in table1_methods() {
        match find(m) {
            Some(r) => s.push_str(&format!(
                "| {}{} | {} | {} | {} | {} | {} | {} |\n",
                display_name(&r.method),
                short(r.frames, frames),
                cell(&r.sr),
                cell(&r.spl),
                share(r.sr.mean, osr),
                share(r.spl.mean, ospl),
                paper(r.paper, true),
                paper(r.paper, false)
            )),
            None => s.push_str(&format!(
                "| {} | (not yet) | | | | {} | {} |\n",
                super::tables::display_name(m),
                paper(paper_result(m), true),
                paper(paper_result(m), false)
            )),
        }
    }
    if let Some((sr, spl)) = report.oracle {
        s.push_str(&format!(
            "| Oracle (full knowledge, these rewards and gamma) | {sr:.2} | {spl:.2} | 100.0 | 100.0 | - | - |\n"
        ));
    }
    s.push_str("\n### Table II: without each component\n\n");
    s.push_str("| Method | 4 hist. SR | 4 hist. SPL | 32 hist. SR | 32 hist. SPL | paper 4 SR | paper 4 SPL | paper 32 SR | paper 32 SPL |\n|---|---|---|---|---|---|---|---|---|\n");
    for m4 in all_methods().into_iter().filter(|m| m.memory == 4) {
        let m32 = Method { kind: m4.kind, memory: 32 };
        let c = |m: Method, sr: bool| {
            find(m).map_or("(not yet)".into(), |r| {
                format!(
                    "{}{}",
                    cell(if sr { &r.sr } else { &r.spl }),
                    if sr { short(r.frames, frames) } else { String::new() }
                )
            })
        };
        let name = if m4.kind == omt_common::model::ModelKind::Omt {
            "OMT (full)".to_string()
        } else {
            super::tables::display_name(m32)
        };
        s.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            c(m4, true),
            c(m4, false),
            c(m32, true),
            c(m32, false),
            paper(paper_result(m4), true),
            paper(paper_result(m4), false),
            paper(paper_result(m32), true),
            paper(paper_result(m32), false)
        ));
    }
    s.push_str(&comparisons_markdown(report));
    s.push_str(&world1_markdown(report));
    s.push_str(&status_markdown(report, resume));
    s
}

/// The paired comparisons as markdown.
fn comparisons_markdown(report: &Report) -> String {
    let mut s = String::new();
    s.push_str(
        "\n### The paper's orderings, paired\n\n\
         Each row is a - b for an ordering the paper reports (a above b), in points. ± over seeds: the \
         standard error of the difference of the two means from the training seeds (both arms with two or \
         more); ± evaluation: from the episodes both met, seed by seed (evaluation noise alone). A difference \
         holds beyond a noise when it is more than twice that standard error.\n\n\
         | a | b | SR a - b | ± over seeds | ± evaluation | SPL a - b | ± over seeds | ± evaluation | paper SR, SPL | verdict |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
    );
    let se_cell = |v: Option<f64>| v.filter(|x| x.is_finite()).map_or("-".into(), |x| format!("{x:.2}"));
    for c in &report.comparisons {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            display_name(&c.a),
            display_name(&c.b),
            pm(c.d_sr, None),
            se_cell(c.seed_se.map(|x| x.0)),
            se_cell(c.eval_se.map(|x| x.0)),
            pm(c.d_spl, None),
            se_cell(c.seed_se.map(|x| x.1)),
            se_cell(c.eval_se.map(|x| x.1)),
            c.paper.map_or("-".into(), |p| format!("{:+.2}, {:+.2}", p.0, p.1)),
            c.verdict
        ));
    }
    if report.comparisons.is_empty() {
        s.push_str("| (no pair finished yet) | | | | | | | | | |\n");
    }
    s
}

/// The second world's section as markdown (empty without second-world evaluations).
fn world1_markdown(report: &Report) -> String {
    let mut s = String::new();
    if !report.world1.is_empty() {
        s.push_str(
            "\n### A second world\n\nThe same checkpoints on the eval rooms of the world `omt-sim build --seed 1` \
             generates (never trained or tuned on), with the same evaluation settings: how much of each result \
             is this world's layout.\n\n| Job | SR, SPL [%] here | SR, SPL [%] second world | episodes |\n|---|---|---|---|\n",
        );
        for w in &report.world1 {
            s.push_str(&format!(
                "| {} | {} | {:.2}, {:.2} | {} |\n",
                w.job,
                w.main.map_or("-".into(), |(a, b)| format!("{a:.2}, {b:.2}")),
                w.world1.0,
                w.world1.1,
                w.episodes
            ));
        }
    }
    s
}

/// The jobs' status table as markdown.
fn status_markdown(report: &Report, resume: &str) -> String {
    let mut s = String::new();
    s.push_str(&format!("\n### Status of the jobs\n\nResume: `{resume}` (finished jobs are skipped; a started one resumes from its newest checkpoint).\n\n"));
    s.push_str("| Job | State | Frames | SR, SPL [%] | Binaries |\n|---|---|---|---|---|\n");
    for j in &report.status {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} |\n",
            j.job,
            j.state,
            j.frames.map_or("-".into(), |f| f.to_string()),
            j.result.map_or("-".into(), |(a, b)| format!("{a:.2}, {b:.2}")),
            j.binaries.as_deref().map_or("-".into(), |c| c.chars().take(10).collect::<String>())
        ));
    }
    s
}

/// The colours of the curves, one per method in the order asked.
const COLOURS: [[u8; 3]; 8] = [
    [30, 90, 200],
    [200, 50, 40],
    [30, 150, 60],
    [150, 60, 170],
    [230, 140, 20],
    [20, 160, 170],
    [120, 90, 50],
    [90, 90, 90],
];

/// Draws val SR and SPL against frames from the runs' `val.jsonl` to `out`; false when no run has one.
pub fn val_curves(args: &TablesArgs, out: &Path) -> Result<bool> {
    let methods = if args.methods.is_empty() { all_methods() } else { args.methods.clone() };
    let (mut sr, mut spl) = ((Vec::new(), Vec::new()), (Vec::new(), Vec::new()));
    let mut colour = 0;
    for m in methods.iter().filter(|m| m.trains()) {
        let mut runs: Vec<Vec<(f64, f64, f64)>> = Vec::new();
        for &seed in &args.seeds {
            let path = args.out.join("runs").join(run_name(*m, seed)).join(crate::train::val::VAL_JSONL);
            let Ok(text) = std::fs::read_to_string(&path) else { continue };
            let mut points = Vec::new();
            for line in text.lines().filter(|l| !l.trim().is_empty()) {
                let v: serde_json::Value = serde_json::from_str(line)
                    .with_context(|| format!("{}: not JSON lines", path.display()))?;
                if let (Some(f), Some(a), Some(b)) =
                    (v["frames"].as_f64(), v["sr"].as_f64(), v["spl"].as_f64())
                {
                    points.push((f, a, b));
                }
            }
            if !points.is_empty() {
                runs.push(points);
            }
        }
        if runs.is_empty() {
            continue;
        }
        let c = COLOURS[colour % COLOURS.len()];
        colour += 1;
        // The seeds that reached each evaluation (by its rank): their mean, lowest and highest.
        let longest = runs.iter().map(Vec::len).max().unwrap_or(0);
        let at = |k: usize, pick: fn(&(f64, f64, f64)) -> f64| -> Vec<f64> {
            runs.iter().filter_map(|r| r.get(k)).map(pick).collect()
        };
        let mean = |xs: Vec<f64>| xs.iter().sum::<f64>() / xs.len() as f64;
        let charts = [(&mut sr, (|p: &(f64, f64, f64)| p.1) as fn(&_) -> f64), (&mut spl, |p| p.2)];
        for ((series, bands), pick) in charts {
            let frames = |k| mean(at(k, |p| p.0));
            if runs.len() > 1 {
                let range = |xs: Vec<f64>| {
                    xs.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)))
                };
                let points =
                    (0..longest).map(|k| (frames(k), range(at(k, pick)))).map(|(f, (lo, hi))| (f, lo, hi));
                bands.push(Band { color: c, points: points.collect() });
            }
            series.push(Series {
                name: format!(
                    "{}{}",
                    m.name().to_uppercase(),
                    if runs.len() > 1 { format!(" ({})", runs.len()) } else { String::new() }
                ),
                color: c,
                points: (0..longest).map(|k| (frames(k), mean(at(k, pick)))).collect(),
            });
        }
    }
    if sr.0.is_empty() {
        return Ok(false);
    }
    line_charts(
        out,
        "VAL ROOMS DURING TRAINING: MEAN OVER SEEDS (LINE, SEEDS IN BRACKETS), LOWEST TO HIGHEST SEED (SHADED)",
        "FRAMES",
        &[
            Chart { title: "VAL SR [%]".into(), series: sr.0, bands: sr.1 },
            Chart { title: "VAL SPL [%]".into(), series: spl.0, bands: spl.1 },
        ],
    )?;
    Ok(true)
}

/// The SR and SPL bars of each table's rows, with their standard errors, the paper's figures as ticks
/// and the oracle's as dashed lines, to `out`; false when no row is finished.
pub fn tables_chart(report: &Report, out: &Path) -> Result<bool> {
    if report.rows.is_empty() {
        return Ok(false);
    }
    let (sr_colour, spl_colour) = ([40, 90, 190], [110, 170, 230]);
    // Every row of the tables, a pending one with its paper ticks only, so the figure shows what is left.
    let group = |m: Method| -> BarGroup {
        let paper = paper_result(m);
        let bar = |value: f64, se: f64, color, reference| Bar { value, se, color, reference };
        match report.rows.iter().find(|r| r.method == m.name()) {
            Some(r) => BarGroup {
                label: format!(
                    "{} ({} seed{})",
                    m.name(),
                    r.sr.seeds,
                    if r.sr.seeds == 1 { "" } else { "s" }
                ),
                bars: vec![
                    bar(r.sr.mean, r.sr.se, sr_colour, paper.map(|p| p.0)),
                    bar(r.spl.mean, r.spl.se, spl_colour, paper.map(|p| p.1)),
                ],
            },
            None => BarGroup {
                label: format!("{} (not yet)", m.name()),
                bars: vec![
                    bar(f64::NAN, f64::NAN, sr_colour, paper.map(|p| p.0)),
                    bar(f64::NAN, f64::NAN, spl_colour, paper.map(|p| p.1)),
                ],
            },
        }
    };
    // The chart font has capitals, digits and a few signs only.
    let legend = vec![
        ("SR".to_string(), sr_colour),
        ("SPL".to_string(), spl_colour),
        (
            "BLACK TICK: PAPER. WHISKER: +-1 SE OVER SEEDS (1 SEED: OVER ITS EPISODES)".to_string(),
            [20, 20, 20],
        ),
    ];
    let lines: Vec<(String, f64, [u8; 3])> = report
        .oracle
        .map(|(_, spl)| vec![("ORACLE SPL".to_string(), spl, [30, 150, 60])])
        .unwrap_or_default();
    let table2 = std::iter::once(Method { kind: omt_common::model::ModelKind::Omt, memory: 4 }).chain(
        all_methods().into_iter().filter(|m| m.memory == 4 && m.kind != omt_common::model::ModelKind::Omt),
    );
    let panels: Vec<BarPanel> = [
        ("TABLE I: UNSEEN ROOMS, KNOWN OBJECTS", table1_methods().into_iter().map(group).collect::<Vec<_>>()),
        ("TABLE II: FULL OMT-4 AND WITHOUT EACH COMPONENT", table2.map(group).collect()),
    ]
    .into_iter()
    .map(|(title, groups)| BarPanel {
        title: title.into(),
        groups,
        lines: lines.clone(),
        legend: legend.clone(),
    })
    .collect();
    bar_charts(out, "SR AND SPL ON THE EVAL ROOMS (PERCENT)", "PERCENT", 100.0, &panels)?;
    Ok(true)
}

/// Writes `tables.md`, `tables.json`, `README.md`, `tables.png` and `val_curves.png` into `args.out`.
pub fn write(args: &TablesArgs, frames: u64) -> Result<Report> {
    if args.seeds.is_empty() {
        bail!("--seeds is empty: give the campaign's training seeds, for example --seeds 0,1,2");
    }
    if !args.out.join("evals").is_dir() {
        bail!(
            "{} has no evals/ folder: --out must be a tables folder (one `omt-learner tables` wrote, or the \
             campaign's docs/results/medium)",
            args.out.display()
        );
    }
    let report = build(args)?;
    let resume = args.resume.clone().unwrap_or_else(|| {
        format!(
            "omt-learner tables --config {} --seeds {} --episodes {} --out {}",
            args.config.display(),
            args.seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(","),
            args.episodes,
            args.out.display()
        )
    });
    let md = markdown(&report, args, frames, &resume);
    let write = |name: &str, text: &str| {
        omt_sim::dataset::write_atomically(&args.out.join(name), text.as_bytes())
            .with_context(|| format!("writing {name} into {}", args.out.display()))
    };
    write("tables.md", &md)?;
    write("tables.json", &serde_json::to_string_pretty(&report)?)?;
    let curves = args.out.join("val_curves.png");
    let has_curves = val_curves(args, &curves)?;
    let has_chart = tables_chart(&report, &args.out.join("tables.png"))?;
    let done = report.status.iter().filter(|s| s.state == "done").count();
    let readme = format!(
        "# {}\n\n{done} of {} jobs done. Written by `omt-learner tables --report` from the evaluations in \
         `evals/` and the runs' records in `runs/` (resolved config, training summary, val.jsonl, curves.png); \
         each evaluation's `BINARIES_COMMIT` names the commit of the binaries that trained and evaluated it.{}\n\n{md}",
        args.title.as_deref().unwrap_or("Tables I and II"),
        report.status.len(),
        [(has_chart, "\n\n![Tables I and II: SR and SPL per method](tables.png)"), (has_curves, "\n\n![val SR and SPL during training](val_curves.png)")]
            .iter()
            .filter(|(has, _)| *has)
            .map(|(_, img)| *img)
            .collect::<String>()
    );
    write("README.md", &readme)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn verdicts_name_the_noise_the_difference_is_beyond() {
        assert_eq!(verdict(3.0, Some(1.0), Some(0.5)), "holds beyond the seed spread");
        assert_eq!(verdict(-3.0, Some(1.0), None), "reversed beyond the seed spread");
        assert_eq!(verdict(1.5, Some(1.0), Some(0.1)), "within the seed spread");
        assert!(verdict(1.5, None, Some(0.5)).starts_with("holds beyond the evaluation's noise"));
        assert_eq!(verdict(0.5, None, Some(0.5)), "within the evaluation's noise");
        assert_eq!(verdict(0.5, None, None), "-");
    }

    #[test]
    fn every_ordering_names_methods_of_the_tables() {
        let all: Vec<String> = all_methods().iter().map(|m| m.name()).collect();
        let o = orderings();
        assert_eq!(o.len(), 9 + 10);
        assert!(o.iter().all(|(a, b)| all.contains(&a.name()) && all.contains(&b.name()) && a != b));
    }

    #[test]
    fn paired_errors_come_from_the_episodes_both_met() {
        let job =
            |seed, eps: &[(f64, f64)]| Job { seed, frames: None, sr: 0.0, spl: 0.0, episodes: eps.to_vec() };
        // Identical episodes: no evaluation noise in the difference.
        let a = [job(0, &[(1.0, 0.5), (0.0, 0.0), (1.0, 1.0)])];
        assert_eq!(paired_se(&a, &a), Some((0.0, 0.0)));
        // Different seeds: nothing paired.
        assert_eq!(paired_se(&a, &[job(1, &[(1.0, 0.5), (0.0, 0.0), (1.0, 1.0)])]), None);
        // d = (1, 0, -1, 0) in SR: sd = sqrt(2/3), se = sd / 2, in points.
        let b = [job(0, &[(1.0, 0.0), (0.0, 0.0), (0.0, 0.0), (1.0, 0.0)])];
        let c = [job(0, &[(0.0, 0.0), (0.0, 0.0), (1.0, 0.0), (1.0, 0.0)])];
        let (se, spl) = paired_se(&b, &c).unwrap();
        assert!((se - 100.0 * (2.0f64 / 3.0).sqrt() / 2.0).abs() < 1e-9, "{se}");
        assert_eq!(spl, 0.0);
    }
}

//! `omt-learner plot`: the learning curves of a run folder as one PNG, drawn with omt's own small
//! raster tools (no plotting or font dependency).
//!
//! Four panels over frames: training success rate and SPL (moving averages over the last `window`
//! episodes), episode return and length (same averages), the three loss terms, and frames/s with the
//! learning rate. Runs whose updates carry learning-health metrics (`health` in `updates.jsonl`) get four
//! more: action probabilities, policy and value health (entropy per step, explained variance, dead head
//! units, advantage spread), gradient norms before and after clipping, and log10 of the update-to-weight
//! ratio per parameter group; each a moving average over `HEALTH_WINDOW` updates. Inputs are the run's
//! `episodes.jsonl` and `updates.jsonl` (docs/training.md), and `val.jsonl` when the run evaluates
//! during training: its SR and SPL per evaluation join the first panel (docs/evaluation.md).

use anyhow::{bail, Context, Result};
use omt_sim::image::Image;
use std::path::Path;

/// One curve: its legend name, colour and points (x = frames in a run's curves).
pub struct Series {
    /// The legend's name (upper case; the font has no lower case); none when empty.
    pub name: String,
    /// RGB.
    pub color: [u8; 3],
    /// (x, y) in drawing order; a non-finite y leaves a gap.
    pub points: Vec<(f64, f64)>,
}

/// One panel of [`line_charts`]: a title and its curves.
pub struct Chart {
    /// The panel's title (upper case).
    pub title: String,
    /// Its curves, each on the panel's one y range.
    pub series: Vec<Series>,
}

fn read_jsonl(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).with_context(|| {
        format!("reading {} (fix: pass a run folder of `omt-learner train`)", path.display())
    })?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        // A run killed mid-write may leave a torn last line; anything else is a real error.
        match serde_json::from_str(line) {
            Ok(v) => rows.push(v),
            Err(_) if i + 1 == text.lines().count() => {}
            Err(e) => {
                bail!("{} line {}: {e} (fix: the file is not omt metrics JSONL)", path.display(), i + 1)
            }
        }
    }
    Ok(rows)
}

fn field(v: &serde_json::Value, key: &str) -> Option<f64> {
    match &v[key] {
        serde_json::Value::Bool(b) => Some(f64::from(u8::from(*b))),
        other => other.as_f64(),
    }
}

/// Trailing moving average of `key` over `window` rows, against the rows' `frames`.
fn moving_average(rows: &[serde_json::Value], key: &str, window: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(rows.len());
    let mut sum = 0.0;
    let values: Vec<(f64, f64)> =
        rows.iter().filter_map(|r| Some((field(r, "frames")?, field(r, key)?))).collect();
    for (i, &(x, y)) in values.iter().enumerate() {
        sum += y;
        if i >= window {
            sum -= values[i - window].1;
        }
        out.push((x, sum / (i + 1).min(window) as f64));
    }
    out
}

fn raw(rows: &[serde_json::Value], key: &str) -> Vec<(f64, f64)> {
    rows.iter().filter_map(|r| Some((field(r, "frames")?, field(r, key)?))).collect()
}

const PANEL_W: i64 = 520;
const PANEL_H: i64 = 300;
const MARGIN: i64 = 50;

fn fmt_tick(v: f64) -> String {
    let a = v.abs();
    if a >= 1e6 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e3 {
        format!("{:.0}K", v / 1e3)
    } else if a >= 10.0 || a == 0.0 {
        format!("{v:.0}")
    } else if a >= 0.1 {
        format!("{v:.2}")
    } else {
        format!("{v:.0e}")
    }
}

/// Draws one panel with its own y range at (ox, oy), x from 0 to `x_max` labelled `x_label`.
fn panel(img: &mut Image, ox: i64, oy: i64, title: &str, series: &[Series], x_max: f64, x_label: &str) {
    let (x0, y0, x1, y1) = (ox + MARGIN, oy + 30, ox + PANEL_W - 15, oy + PANEL_H - 30);
    img.text(ox + MARGIN, oy + 8, title, 2, [20, 20, 20]);
    img.outline(x0, y0, x1, y1, 1, [120, 120, 120]);
    let ys = series.iter().flat_map(|s| s.points.iter().map(|p| p.1)).filter(|y| y.is_finite());
    let (mut lo, mut hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
    if !lo.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        (lo, hi) = (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    (lo, hi) = (lo - pad, hi + pad);
    let px = |x: f64| x0 + ((x / x_max.max(1.0)) * (x1 - x0) as f64) as i64;
    let py = |y: f64| y1 - (((y - lo) / (hi - lo)) * (y1 - y0) as f64) as i64;
    for k in 0..=4 {
        let y = lo + (hi - lo) * k as f64 / 4.0;
        let label = fmt_tick(y);
        img.text(x0 - 6 - Image::text_width(&label, 1), py(y) - 2, &label, 1, [60, 60, 60]);
        img.line(x0, py(y), x0 + 4, py(y), 1, [120, 120, 120]);
        let x = x_max * k as f64 / 4.0;
        let label = fmt_tick(x);
        img.text(px(x) - Image::text_width(&label, 1) / 2, y1 + 6, &label, 1, [60, 60, 60]);
    }
    img.text(x1 - Image::text_width(x_label, 1), y1 + 16, x_label, 1, [60, 60, 60]);
    let mut lx = x0 + 8;
    for s in series {
        if !s.name.is_empty() {
            img.fill(lx, y0 + 6, lx + 10, y0 + 10, s.color);
            img.text(lx + 14, y0 + 5, &s.name, 1, s.color);
            lx += 24 + Image::text_width(&s.name, 1);
        }
        for w in s.points.windows(2) {
            if w[0].1.is_finite() && w[1].1.is_finite() {
                img.line(px(w[0].0), py(w[0].1), px(w[1].0), py(w[1].1), 2, s.color);
            }
        }
    }
}

/// Writes the learning curves of `run_dir` to `out`; `window` episodes per moving average.
pub fn plot(run_dir: &Path, out: &Path, window: usize) -> Result<()> {
    let episodes = read_jsonl(&run_dir.join("episodes.jsonl"))?;
    let updates = read_jsonl(&run_dir.join("updates.jsonl"))?;
    if episodes.is_empty() && updates.is_empty() {
        bail!("{} has no metrics yet (fix: let the run train for a while first)", run_dir.display());
    }
    let x_max = updates.iter().chain(&episodes).filter_map(|r| field(r, "frames")).fold(1.0, f64::max);
    let w = window.max(1);
    let (blue, red, green, grey) = ([30, 90, 200], [200, 50, 40], [30, 150, 60], [110, 110, 110]);
    let rows = if updates.iter().any(|u| u["health"].is_object()) { 4 } else { 2 };
    let mut img = Image::new(2 * PANEL_W as usize, rows * PANEL_H as usize + 40, [250, 250, 250]);
    let name = run_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    img.text(MARGIN, 10, &name, 2, [0, 0, 0]);
    let top = 30;
    let success =
        Series { name: "SUCCESS".into(), color: blue, points: moving_average(&episodes, "success", w) };
    let spl = Series { name: "SPL".into(), color: green, points: moving_average(&episodes, "spl", w) };
    let mut rates = vec![success, spl];
    // The evaluations during training (`val.jsonl`), in percent like the summaries: as fractions here.
    let val_path = run_dir.join(crate::train::val::VAL_JSONL);
    let val = if val_path.exists() { read_jsonl(&val_path)? } else { Vec::new() };
    let val_points =
        |key: &str| -> Vec<(f64, f64)> { raw(&val, key).into_iter().map(|(x, y)| (x, y / 100.0)).collect() };
    let title = if val.is_empty() {
        format!("TRAIN SR, SPL (LAST {w} EPISODES)")
    } else {
        rates.push(Series { name: "VAL SR".into(), color: red, points: val_points("sr") });
        rates.push(Series { name: "VAL SPL".into(), color: grey, points: val_points("spl") });
        format!("TRAIN SR, SPL (LAST {w} EPISODES); VAL")
    };
    panel(&mut img, 0, top, &title, &rates, x_max, "FRAMES");
    let ret = Series { name: "RETURN".into(), color: red, points: moving_average(&episodes, "return", w) };
    panel(&mut img, PANEL_W, top, "EPISODE RETURN", &[ret], x_max, "FRAMES");
    let losses = [
        Series { name: "POLICY".into(), color: blue, points: raw(&updates, "policy_loss") },
        Series { name: "VALUE".into(), color: red, points: raw(&updates, "value_loss") },
        Series { name: "ENTROPY".into(), color: green, points: raw(&updates, "entropy") },
    ];
    panel(&mut img, 0, top + PANEL_H, "LOSSES PER UPDATE", &losses, x_max, "FRAMES");
    let len = Series { name: "LENGTH".into(), color: grey, points: moving_average(&episodes, "length", w) };
    panel(&mut img, PANEL_W, top + PANEL_H, "EPISODE LENGTH", &[len], x_max, "FRAMES");
    if updates.iter().any(|u| u["health"].is_object()) {
        health_panels(&mut img, &updates, top + 2 * PANEL_H, x_max);
    }
    img.save_png(out).with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// Draws `charts` two per row under `title`, over one x axis from 0 to the largest x (labelled
/// `x_label`), and writes the PNG to `out`: the panels of a run's curves for other figures over time
/// (the soak's memory per process, `tests/soak.rs`).
pub fn line_charts(out: &Path, title: &str, x_label: &str, charts: &[Chart]) -> Result<()> {
    let points = charts.iter().flat_map(|c| &c.series).flat_map(|s| &s.points);
    let x_max = points.map(|p| p.0).fold(1.0, f64::max);
    let rows = charts.len().div_ceil(2).max(1);
    let mut img = Image::new(2 * PANEL_W as usize, rows * PANEL_H as usize + 40, [250, 250, 250]);
    img.text(MARGIN, 10, title, 2, [0, 0, 0]);
    for (i, c) in charts.iter().enumerate() {
        let (ox, oy) = ((i % 2) as i64 * PANEL_W, 30 + (i / 2) as i64 * PANEL_H);
        panel(&mut img, ox, oy, &c.title, &c.series, x_max, x_label);
    }
    img.save_png(out).with_context(|| format!("writing {}", out.display()))
}

/// Updates per moving average of the health curves.
const HEALTH_WINDOW: usize = 20;

/// Trailing moving average over `HEALTH_WINDOW` updates of a value read from each update's `health`.
fn health_curve(
    updates: &[serde_json::Value],
    get: impl Fn(&serde_json::Value) -> Option<f64>,
) -> Vec<(f64, f64)> {
    let rows: Vec<serde_json::Value> = updates
        .iter()
        .filter_map(|u| {
            let y = get(&u["health"])?;
            Some(serde_json::json!({"frames": field(u, "frames")?, "y": y}))
        })
        .collect();
    moving_average(&rows, "y", HEALTH_WINDOW)
}

/// The four health panels (two rows) at height `oy`.
fn health_panels(img: &mut Image, updates: &[serde_json::Value], oy: i64, x_max: f64) {
    let (blue, red, green, grey) = ([30, 90, 200], [200, 50, 40], [30, 150, 60], [110, 110, 110]);
    let (purple, orange) = ([130, 60, 170], [220, 130, 20]);
    let prob = |i: usize| move |h: &serde_json::Value| h["action_probs"][i].as_f64();
    let curve = |get: &dyn Fn(&serde_json::Value) -> Option<f64>| health_curve(updates, get);
    let actions = [
        Series { name: "DONE".into(), color: red, points: curve(&prob(8)) },
        Series { name: "AHEAD".into(), color: blue, points: curve(&prob(0)) },
        Series {
            name: "ROTATE".into(),
            color: green,
            points: curve(&|h| Some(h["action_probs"][1].as_f64()? + h["action_probs"][2].as_f64()?)),
        },
        Series {
            name: "LOOK".into(),
            color: grey,
            points: curve(&|h| Some(h["action_probs"][4].as_f64()? + h["action_probs"][5].as_f64()?)),
        },
    ];
    panel(img, 0, oy, "MEAN ACTION PROBABILITY", &actions, x_max, "FRAMES");
    let policy = [
        Series {
            name: "ENTROPY/STEP".into(),
            color: blue,
            points: curve(&|h| h["entropy_per_step"].as_f64()),
        },
        Series {
            name: "EXPL. VAR (>= -1)".into(),
            color: red,
            points: curve(&|h| h["explained_variance"].as_f64().map(|v| v.max(-1.0))),
        },
        Series {
            name: "DEAD HEAD UNITS".into(),
            color: grey,
            points: curve(&|h| h["dead_head_units"].as_f64()),
        },
        Series { name: "ADV STD".into(), color: green, points: curve(&|h| h["advantage_std"].as_f64()) },
    ];
    panel(img, PANEL_W, oy, "POLICY AND VALUE HEALTH", &policy, x_max, "FRAMES");
    let grads = [
        Series { name: "BEFORE CLIP".into(), color: red, points: raw(updates, "grad_norm") },
        Series {
            name: "AFTER CLIP".into(),
            color: blue,
            points: curve(&|h| h["grad_norm_clipped"].as_f64()),
        },
    ];
    panel(img, 0, oy + PANEL_H, "GRADIENT NORM", &grads, x_max, "FRAMES");
    let colors = [blue, red, green, purple, orange, grey];
    let mut groups: Vec<String> = updates
        .iter()
        .filter_map(|u| u["health"]["update_ratio"].as_object())
        .flat_map(|m| m.keys().cloned())
        .collect();
    groups.sort();
    groups.dedup();
    let ratios: Vec<Series> = groups
        .iter()
        .take(colors.len())
        .zip(colors)
        .map(|(g, color)| Series {
            name: g.to_uppercase(),
            color,
            points: curve(&|h| h["update_ratio"][g.as_str()].as_f64().filter(|r| *r > 0.0).map(f64::log10)),
        })
        .collect();
    panel(img, PANEL_W, oy + PANEL_H, "LOG10 |STEP| / |WEIGHTS| PER GROUP", &ratios, x_max, "FRAMES");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_average_is_trailing() {
        let rows: Vec<serde_json::Value> =
            (0..5).map(|i| serde_json::json!({"frames": i * 10, "success": i % 2 == 1, "x": i})).collect();
        let avg = moving_average(&rows, "x", 2);
        assert_eq!(avg, vec![(0.0, 0.0), (10.0, 0.5), (20.0, 1.5), (30.0, 2.5), (40.0, 3.5)]);
        let sr = moving_average(&rows, "success", 10);
        assert_eq!(sr[1], (10.0, 0.5));
    }

    #[test]
    fn line_charts_draw_two_panels_per_row() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("charts.png");
        let curve =
            |name: &str| Series { name: name.into(), color: [0, 0, 0], points: vec![(0.0, 1.0), (9.0, 2.0)] };
        let chart = |title: &str| Chart { title: title.into(), series: vec![curve("A"), curve("")] };
        line_charts(&out, "TITLE", "SECONDS", &[chart("ONE"), chart("TWO"), chart("THREE")]).unwrap();
        let bytes = std::fs::read(&out).unwrap();
        let (width, height) = (
            u32::from_be_bytes([bytes[16], bytes[17], bytes[18], bytes[19]]),
            u32::from_be_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]),
        );
        assert_eq!((width, height), (2 * PANEL_W as u32, 2 * PANEL_H as u32 + 40));
    }

    #[test]
    fn a_run_folder_plots_and_a_bad_one_names_the_fix() {
        let dir = tempfile::tempdir().unwrap();
        let ep: String = (0..50)
            .map(|i| {
                format!(
                    "{{\"frames\":{},\"success\":{},\"spl\":0.5,\"return\":0.1,\"length\":7}}\n",
                    i * 20,
                    i % 3 == 0
                )
            })
            .collect();
        std::fs::write(dir.path().join("episodes.jsonl"), ep).unwrap();
        let up: String = (0..10)
            .map(|i| {
                format!(
                    "{{\"frames\":{},\"policy_loss\":0.1,\"value_loss\":0.2,\"entropy\":2.1,\"grad_norm\":3.0,\
                     \"health\":{{\"action_probs\":[0.1,0.1,0.1,0.1,0.1,0.1,0.1,0.1,0.2],\"entropy_per_step\":2.1,\
                     \"explained_variance\":0.3,\"dead_head_units\":0.1,\"advantage_std\":0.5,\
                     \"grad_norm_clipped\":3.0,\"update_ratio\":{{\"f_v\":0.001,\"head\":0.01}}}}}}\n",
                    i * 100
                )
            })
            .collect();
        // A torn last line (a killed run) is tolerated.
        std::fs::write(dir.path().join("updates.jsonl"), up + "{\"frames\":10").unwrap();
        let out = dir.path().join("curves.png");
        plot(dir.path(), &out, 20).unwrap();
        assert!(std::fs::metadata(&out).unwrap().len() > 1000);
        // With health metrics the figure has four rows of panels.
        // (PNG: the IHDR chunk's height is the big-endian u32 at bytes 20..24.)
        let bytes = std::fs::read(&out).unwrap();
        let height = u32::from_be_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]);
        assert_eq!(height, 4 * PANEL_H as u32 + 40);
        let err = plot(&dir.path().join("nope"), &out, 20).unwrap_err().to_string();
        assert!(err.contains("episodes.jsonl") && err.contains("fix"), "{err}");
    }
}

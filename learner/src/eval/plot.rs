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

/// A translucent range behind a panel's curves (the spread of several runs about their mean).
pub struct Band {
    /// RGB, mixed into the background at [`BAND_ALPHA`].
    pub color: [u8; 3],
    /// (x, low, high) in drawing order.
    pub points: Vec<(f64, f64, f64)>,
}

/// The weight of a band's colour over what lies under it: light enough that two overlapping bands
/// and every curve stay visible.
const BAND_ALPHA: f32 = 0.22;

/// One panel of [`line_charts`]: a title, its curves and the bands behind them.
pub struct Chart {
    /// The panel's title (upper case).
    pub title: String,
    /// Its curves, each on the panel's one y range.
    pub series: Vec<Series>,
    /// Shaded ranges drawn under the curves, on the same y range.
    pub bands: Vec<Band>,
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
    banded_panel(img, (ox, oy), title, series, &[], x_max, x_label);
}

/// [`panel`] with `bands` shaded under the curves; the y range covers both.
fn banded_panel(
    img: &mut Image,
    (ox, oy): (i64, i64),
    title: &str,
    series: &[Series],
    bands: &[Band],
    x_max: f64,
    x_label: &str,
) {
    let (x0, y0, x1, y1) = (ox + MARGIN, oy + 30, ox + PANEL_W - 15, oy + PANEL_H - 30);
    img.text(ox + MARGIN, oy + 8, title, 2, [20, 20, 20]);
    img.outline(x0, y0, x1, y1, 1, [120, 120, 120]);
    let band_ys = bands.iter().flat_map(|b| b.points.iter().flat_map(|p| [p.1, p.2]));
    let ys =
        series.iter().flat_map(|s| s.points.iter().map(|p| p.1)).chain(band_ys).filter(|y| y.is_finite());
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
    for b in bands {
        for w in b.points.windows(2) {
            let ((xa, la, ha), (xb, lb, hb)) = (w[0], w[1]);
            if ![la, ha, lb, hb].iter().all(|v| v.is_finite()) {
                continue;
            }
            let (ca, cb) = (px(xa), px(xb).max(px(xa) + 1));
            // The last column belongs to the next segment, so joins are not shaded twice.
            for c in ca..cb {
                let t = (c - ca) as f64 / (cb - ca) as f64;
                let (l, h) = (la + t * (lb - la), ha + t * (hb - ha));
                for r in py(h.max(l))..=py(h.min(l)) {
                    img.blend(c, r, b.color, BAND_ALPHA);
                }
            }
        }
    }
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
        banded_panel(&mut img, (ox, oy), &c.title, &c.series, &c.bands, x_max, x_label);
    }
    img.save_png(out).with_context(|| format!("writing {}", out.display()))
}

/// One bar of a [`BarGroup`]: a value with its standard error and, where there is one, a reference
/// value drawn as a tick across it (the paper's figure in the tables' chart). A non-finite value
/// draws the tick alone (a row not yet measured).
pub struct Bar {
    /// The bar's height, on the panel's y axis.
    pub value: f64,
    /// Its standard error, drawn as a whisker of +- one SE (none when not finite).
    pub se: f64,
    /// RGB.
    pub color: [u8; 3],
    /// A reference value marked by a black tick.
    pub reference: Option<f64>,
}

/// Bars side by side over one label on a [`BarPanel`]'s x axis.
pub struct BarGroup {
    /// Under the group (upper case); split over two lines at its first space when it is wider than
    /// the group.
    pub label: String,
    /// The bars, left to right.
    pub bars: Vec<Bar>,
}

/// One panel of [`bar_charts`].
pub struct BarPanel {
    /// The panel's title (upper case).
    pub title: String,
    /// The groups, left to right.
    pub groups: Vec<BarGroup>,
    /// Horizontal dashed lines across the panel: (legend name, y, colour).
    pub lines: Vec<(String, f64, [u8; 3])>,
    /// The legend: (name, colour) of the bars' meanings.
    pub legend: Vec<(String, [u8; 3])>,
}

/// Width and height of one [`BarPanel`].
const BAR_PANEL: (i64, i64) = (1040, 330);

/// Draws `panels` one under another under `title`, each on a y axis from 0 to `y_max` labelled
/// `y_label`, and writes the PNG to `out` (the tables' figure, `tables.png` of `omt-learner tables
/// --report`).
pub fn bar_charts(out: &Path, title: &str, y_label: &str, y_max: f64, panels: &[BarPanel]) -> Result<()> {
    if panels.is_empty() {
        bail!("no panels to draw for {}", out.display());
    }
    let (w, h) = BAR_PANEL;
    let mut img = Image::new(w as usize, panels.len() * h as usize + 40, [250, 250, 250]);
    img.text(MARGIN, 10, title, 2, [0, 0, 0]);
    for (i, p) in panels.iter().enumerate() {
        bar_panel(&mut img, 30 + i as i64 * h, p, y_label, y_max);
    }
    img.save_png(out).with_context(|| format!("writing {}", out.display()))
}

fn bar_panel(img: &mut Image, oy: i64, p: &BarPanel, y_label: &str, y_max: f64) {
    let (w, h) = BAR_PANEL;
    let (x0, y0, x1, y1) = (MARGIN, oy + 30, w - 15, oy + h - 50);
    let grey = [60, 60, 60];
    img.text(MARGIN, oy + 8, &p.title, 2, [20, 20, 20]);
    img.outline(x0, y0, x1, y1, 1, [120, 120, 120]);
    let py = |y: f64| y1 - ((y.clamp(0.0, y_max) / y_max) * (y1 - y0) as f64) as i64;
    for k in 0..=4 {
        let y = y_max * k as f64 / 4.0;
        let label = fmt_tick(y);
        img.text(x0 - 6 - Image::text_width(&label, 1), py(y) - 2, &label, 1, grey);
        img.line(x0, py(y), x1 - 1, py(y), 1, [225, 225, 225]);
    }
    img.text(x0 - 40, y0 - 10, y_label, 1, grey);
    for (_, y, c) in &p.lines {
        let mut x = x0 + 1;
        while x < x1 - 1 {
            img.line(x, py(*y), (x + 6).min(x1 - 2), py(*y), 1, *c);
            x += 12;
        }
    }
    let slot = (x1 - x0) / p.groups.len().max(1) as i64;
    for (g, group) in p.groups.iter().enumerate() {
        let gx = x0 + g as i64 * slot;
        let n = group.bars.len().max(1) as i64;
        let bar_w = ((slot - 24) / n).min(40);
        let left = gx + (slot - bar_w * n) / 2;
        for (b, bar) in group.bars.iter().enumerate() {
            let (bx0, bx1) = (left + b as i64 * bar_w + 2, left + (b as i64 + 1) * bar_w - 2);
            let mid = (bx0 + bx1) / 2;
            let measured = bar.value.is_finite();
            if measured {
                img.fill(bx0, py(bar.value), bx1, y1, bar.color);
                if bar.se.is_finite() && bar.se > 0.0 {
                    let (top, bottom) = (py(bar.value + bar.se), py(bar.value - bar.se));
                    img.line(mid, top, mid, bottom, 1, [0, 0, 0]);
                    img.line(mid - 3, top, mid + 3, top, 1, [0, 0, 0]);
                    img.line(mid - 3, bottom, mid + 3, bottom, 1, [0, 0, 0]);
                }
            }
            // Over the bar, and alone for a row not yet measured.
            if let Some(r) = bar.reference.filter(|r| r.is_finite()) {
                img.line(bx0 - 2, py(r), bx1 + 2, py(r), 2, [0, 0, 0]);
            }
            if !measured {
                continue;
            }
            let label = format!("{:.0}", bar.value);
            img.text(mid - Image::text_width(&label, 1) / 2, py(bar.value) - 9, &label, 1, grey);
        }
        let label = group.label.to_uppercase();
        let lines: Vec<&str> = match label.split_once(' ') {
            Some((a, b)) if Image::text_width(&label, 1) > slot - 4 => vec![a, b],
            _ => vec![label.as_str()],
        };
        for (k, line) in lines.iter().enumerate() {
            let cx = gx + slot / 2 - Image::text_width(line, 1) / 2;
            img.text(cx, y1 + 8 + 9 * k as i64, line, 1, [20, 20, 20]);
        }
    }
    let mut lx = x0 + 8;
    let names =
        p.legend.iter().map(|(n, c)| (n, *c, false)).chain(p.lines.iter().map(|(n, _, c)| (n, *c, true)));
    for (name, c, dashed) in names {
        if dashed {
            img.line(lx, y0 + 8, lx + 4, y0 + 8, 1, c);
            img.line(lx + 7, y0 + 8, lx + 10, y0 + 8, 1, c);
        } else {
            img.fill(lx, y0 + 6, lx + 10, y0 + 10, c);
        }
        img.text(lx + 14, y0 + 5, name, 1, c);
        lx += 24 + Image::text_width(name, 1);
    }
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
        let band = Band { color: [200, 0, 0], points: vec![(0.0, 0.5, 1.5), (9.0, 1.0, 3.0)] };
        let chart = |title: &str| Chart {
            title: title.into(),
            series: vec![curve("A"), curve("")],
            bands: Vec::new(),
        };
        let mut banded = chart("TWO");
        banded.bands.push(band);
        line_charts(&out, "TITLE", "SECONDS", &[chart("ONE"), banded, chart("THREE")]).unwrap();
        let (width, height, pixels) = decode(&out);
        assert_eq!((width, height), (2 * PANEL_W as u32, 2 * PANEL_H as u32 + 40));
        // The band of the second panel tints its area red; the first panel has none.
        let reddish = |x0: u32, x1: u32| {
            (x0..x1)
                .flat_map(|x| (0..height).map(move |y| (x, y)))
                .filter(|&(x, y)| {
                    let k = ((y * width + x) * 3) as usize;
                    let [r, g, b] = [0, 1, 2].map(|c| i32::from(pixels[k + c]));
                    r > g + 30 && r > b + 30
                })
                .count()
        };
        assert!(reddish(PANEL_W as u32, 2 * PANEL_W as u32) > 1000);
        assert_eq!(reddish(0, PANEL_W as u32), 0);
    }

    /// Width, height and RGB bytes of a PNG.
    fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    #[test]
    fn bar_charts_draw_bars_to_their_values() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("bars.png");
        let bar = |value: f64| Bar { value, se: 2.0, color: [0, 0, 255], reference: Some(value + 10.0) };
        let panel = BarPanel {
            title: "T".into(),
            groups: vec![
                BarGroup { label: "SHORT".into(), bars: vec![bar(25.0)] },
                BarGroup { label: "A NAME WIDER THAN ITS GROUP IS".into(), bars: vec![bar(100.0)] },
            ],
            lines: vec![("ORACLE".into(), 50.0, [0, 150, 0])],
            legend: vec![("SR".into(), [0, 0, 200])],
        };
        bar_charts(&out, "TITLE", "%", 100.0, &[panel]).unwrap();
        let (width, height, pixels) = decode(&out);
        assert_eq!((width as i64, height as i64), (BAR_PANEL.0, BAR_PANEL.1 + 40));
        // Blue pixels in each group's column, the second's bar four times the first's height.
        let blue_rows = |x0: i64, x1: i64| {
            (0..height as i64)
                .filter(|&y| {
                    (x0..x1).any(|x| {
                        let k = ((y * width as i64 + x) * 3) as usize;
                        pixels[k..k + 3] == [0, 0, 255]
                    })
                })
                .count() as f64
        };
        let half = (MARGIN + BAR_PANEL.0 - 15) / 2;
        let (a, b) = (blue_rows(MARGIN, half), blue_rows(half, BAR_PANEL.0));
        assert!((b / a - 4.0).abs() < 0.2, "bar heights {a} and {b}");
        let err = bar_charts(&dir.path().join("none.png"), "T", "%", 100.0, &[]).unwrap_err();
        assert!(err.to_string().contains("none.png"));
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

//! What an evaluation reports: one [`EpisodeRecord`] per episode (a line of `episodes.jsonl`), and
//! success rate and SPL over groups of them ([`Breakdown`]: overall, per room type, per target), for all
//! episodes and for those with d* >= 5 as the reference reports both.
//!
//! SR is the percentage of episodes that end with Done while the target is visible. SPL (Anderson et
//! al. 2018) is the mean over episodes of `success * d* / max(d, d*)`, in percent, with `d` the moves
//! taken (the final Done is not a move) and `d*` the fewest actions from the start to a state that sees
//! the target; the per-episode value is [`omt_sim::offline::spl`].

use omt_common::objects::RoomType;
use serde::{Deserialize, Serialize};

/// The d* threshold of the reference's second set of numbers.
pub const LONG_EPISODE_D: u32 = 5;

/// One evaluated episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Position in the evaluation's episode list (room, then target, then rank).
    pub index: usize,
    /// Room name.
    pub scene: String,
    /// Room type (`kitchen`, `living_room`, `bedroom`, `bathroom`).
    pub room_type: String,
    /// Target object name.
    pub target: String,
    /// Rank of the episode among its (room, target)'s episodes.
    pub rank: usize,
    /// Start state index in the room's dataset file.
    pub start: usize,
    /// The start as `x,z,rotation,horizon` (what `omt-sim map --from` takes).
    pub start_label: String,
    /// Fewest actions from the start to a state that sees the target.
    pub d_star: u32,
    /// Steps taken, the final Done included.
    pub length: u32,
    /// Moves taken: `length` less the final Done when the episode ended with Done.
    pub moves: u32,
    /// Done while the target was visible.
    pub success: bool,
    /// `success * d* / max(moves, d*)`.
    pub spl: f32,
    /// Sum of the rewards of paper eq. 6 (unclipped).
    #[serde(rename = "return")]
    pub episode_return: f32,
    /// The actions taken, as indices in the reference order (0 MoveAhead .. 8 Done).
    pub actions: Vec<u8>,
}

/// Success rate and SPL of a group of episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    /// Episodes in the group.
    pub episodes: usize,
    /// Success rate in percent (`None` for an empty group).
    pub sr: Option<f64>,
    /// SPL in percent (`None` for an empty group).
    pub spl: Option<f64>,
}

/// A [`Rate`] of one room type.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TypeRate {
    /// Room type name.
    pub room_type: String,
    /// Its numbers.
    #[serde(flatten)]
    pub rate: Rate,
}

/// A [`Rate`] of one target of one room type (GarbageCan and Bowl are targets of two types).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TargetRate {
    /// Room type name.
    pub room_type: String,
    /// Target name.
    pub target: String,
    /// Its numbers.
    #[serde(flatten)]
    pub rate: Rate,
}

/// SR and SPL overall, per room type and per target, for one set of episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Breakdown {
    /// All episodes of the set.
    pub overall: Rate,
    /// Per room type, in iTHOR order; types without episodes are left out.
    pub by_type: Vec<TypeRate>,
    /// Per (room type, target), in the paper's target order; pairs without episodes are left out.
    pub by_target: Vec<TargetRate>,
}

/// The SR and SPL of `episodes`.
pub fn rate<'a>(episodes: impl IntoIterator<Item = &'a EpisodeRecord>) -> Rate {
    let (mut n, mut successes, mut spl) = (0usize, 0usize, 0f64);
    for e in episodes {
        n += 1;
        successes += usize::from(e.success);
        spl += f64::from(e.spl);
    }
    let pct = |x: f64| (n > 0).then(|| 100.0 * x / n as f64);
    Rate { episodes: n, sr: pct(successes as f64), spl: pct(spl) }
}

/// SR and SPL of the episodes with `d* >= min_d` (0 takes all), overall, per type and per target.
pub fn breakdown(records: &[EpisodeRecord], min_d: u32) -> Breakdown {
    let kept: Vec<&EpisodeRecord> = records.iter().filter(|e| e.d_star >= min_d).collect();
    let mut by_type = Vec::new();
    let mut by_target = Vec::new();
    for ty in RoomType::ALL {
        let of_type: Vec<&EpisodeRecord> =
            kept.iter().copied().filter(|e| e.room_type == ty.name()).collect();
        if of_type.is_empty() {
            continue;
        }
        by_type.push(TypeRate { room_type: ty.name().to_owned(), rate: rate(of_type.iter().copied()) });
        for target in ty.targets() {
            let r = rate(of_type.iter().copied().filter(|e| e.target == *target));
            if r.episodes > 0 {
                by_target.push(TargetRate {
                    room_type: ty.name().to_owned(),
                    target: (*target).to_owned(),
                    rate: r,
                });
            }
        }
    }
    Breakdown { overall: rate(kept.iter().copied()), by_type, by_target }
}

fn pct(v: Option<f64>) -> String {
    v.map_or_else(|| "-".to_owned(), |v| format!("{v:.2}"))
}

/// The markdown table of `all` (every episode) beside `long` (d* >= 5): one row overall, one per room
/// type and one per target.
pub fn markdown(title: &str, all: &Breakdown, long: &Breakdown) -> String {
    let mut out = format!(
        "## {title}\n\n| group | episodes | SR % | SPL % | episodes (d* >= {d}) | SR % (d* >= {d}) | SPL % (d* >= {d}) |\n|---|---:|---:|---:|---:|---:|---:|\n",
        d = LONG_EPISODE_D
    );
    let empty = Rate { episodes: 0, sr: None, spl: None };
    let mut row = |name: &str, a: &Rate, b: &Rate| {
        out.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} |\n",
            a.episodes,
            pct(a.sr),
            pct(a.spl),
            b.episodes,
            pct(b.sr),
            pct(b.spl)
        ));
    };
    row("**all**", &all.overall, &long.overall);
    for t in &all.by_type {
        let b = long.by_type.iter().find(|x| x.room_type == t.room_type).map_or(&empty, |x| &x.rate);
        row(&format!("**{}**", t.room_type), &t.rate, b);
    }
    for t in &all.by_target {
        let b = long
            .by_target
            .iter()
            .find(|x| x.room_type == t.room_type && x.target == t.target)
            .map_or(&empty, |x| &x.rate);
        row(&format!("{} / {}", t.room_type, t.target), &t.rate, b);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use omt_sim::offline::spl;

    fn episode(room_type: &str, target: &str, d_star: u32, moves: u32, success: bool) -> EpisodeRecord {
        EpisodeRecord {
            index: 0,
            scene: "FloorPlan22".into(),
            room_type: room_type.into(),
            target: target.into(),
            rank: 0,
            start: 0,
            start_label: "0,0,0,0".into(),
            d_star,
            length: moves + u32::from(success),
            moves,
            success,
            spl: spl(success, d_star, moves),
            episode_return: 0.0,
            actions: Vec::new(),
        }
    }

    fn close(a: Option<f64>, b: f64) -> bool {
        // Per-episode SPL is f32: 0.8 is stored as 0.800000012.
        a.is_some_and(|a| (a - b).abs() < 1e-4)
    }

    #[test]
    fn sr_and_spl_of_hand_made_episodes() {
        let eps = vec![
            // SPL 1: an optimal success.
            episode("kitchen", "Toaster", 4, 4, true),
            // SPL 0.5: twice the moves needed.
            episode("kitchen", "Toaster", 6, 12, true),
            // A failure counts 0 in both.
            episode("kitchen", "Fridge", 8, 300, false),
            // SPL 0.8.
            episode("bathroom", "Sink", 8, 10, true),
        ];
        let all = breakdown(&eps, 0);
        assert_eq!(all.overall.episodes, 4);
        assert!(close(all.overall.sr, 75.0), "{:?}", all.overall);
        assert!(close(all.overall.spl, 100.0 * (1.0 + 0.5 + 0.0 + 0.8) / 4.0), "{:?}", all.overall);
        let names: Vec<&str> = all.by_type.iter().map(|t| t.room_type.as_str()).collect();
        assert_eq!(names, ["kitchen", "bathroom"], "iTHOR order, empty types left out");
        assert!(close(all.by_type[0].rate.sr, 200.0 / 3.0));
        assert!(close(all.by_type[0].rate.spl, 50.0));
        assert!(close(all.by_type[1].rate.spl, 80.0));
        let targets: Vec<(&str, usize)> =
            all.by_target.iter().map(|t| (t.target.as_str(), t.rate.episodes)).collect();
        assert_eq!(targets, [("Toaster", 2), ("Fridge", 1), ("Sink", 1)], "the paper's target order");
        assert!(close(all.by_target[0].rate.spl, 75.0));
        assert!(close(all.by_target[1].rate.sr, 0.0));
    }

    #[test]
    fn the_long_set_keeps_episodes_with_d_star_at_least_5() {
        let eps = vec![
            episode("kitchen", "Toaster", 4, 4, true),
            episode("kitchen", "Toaster", 5, 10, true),
            episode("kitchen", "Fridge", 8, 300, false),
        ];
        let long = breakdown(&eps, LONG_EPISODE_D);
        assert_eq!(long.overall.episodes, 2, "d* = 4 is left out, d* = 5 kept");
        assert!(close(long.overall.sr, 50.0));
        assert!(close(long.overall.spl, 25.0));
        assert_eq!(long.by_target.len(), 2);
        let none = breakdown(&eps, 100);
        assert_eq!(none.overall, Rate { episodes: 0, sr: None, spl: None });
        assert!(none.by_type.is_empty() && none.by_target.is_empty());
    }

    #[test]
    fn a_target_of_two_room_types_is_counted_per_type() {
        let eps = vec![episode("kitchen", "Bowl", 3, 3, true), episode("living_room", "Bowl", 3, 9, false)];
        let all = breakdown(&eps, 0);
        assert_eq!(all.by_target.len(), 2);
        assert!(close(all.by_target[0].rate.sr, 100.0) && all.by_target[0].room_type == "kitchen");
        assert!(close(all.by_target[1].rate.sr, 0.0) && all.by_target[1].room_type == "living_room");
    }

    #[test]
    fn markdown_has_a_row_per_group_and_dashes_for_empty_ones() {
        let eps = vec![episode("kitchen", "Toaster", 4, 4, true), episode("kitchen", "Fridge", 8, 8, true)];
        let md = markdown("t", &breakdown(&eps, 0), &breakdown(&eps, LONG_EPISODE_D));
        assert!(md.contains("| **all** | 2 | 100.00 | 100.00 | 1 | 100.00 | 100.00 |"), "{md}");
        assert!(md.contains("| kitchen / Toaster | 1 | 100.00 | 100.00 | 0 | - | - |"), "{md}");
        assert_eq!(md.lines().filter(|l| l.starts_with("| ")).count(), 5, "{md}");
    }

    #[test]
    fn records_round_trip_through_json_with_return_named_return() {
        let e = episode("bedroom", "Lamp", 7, 9, true);
        let line = serde_json::to_string(&e).unwrap();
        assert!(line.contains("\"return\":"), "{line}");
        assert_eq!(serde_json::from_str::<EpisodeRecord>(&line).unwrap(), e);
    }
}

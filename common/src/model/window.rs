//! The memory windows of a learner batch: which steps each output position's window reads (its
//! episode's last T steps at most), grouped by filled length so that windows of short episodes are
//! computed narrow. The omt variants and the baseline both gather their windows by a [`WindowPlan`].

use tch::{Device, Tensor};

use super::inputs::ints;

/// How wide the learner's windows are.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Widths {
    /// Every window at the full width T (untrimmed, and the MLP core).
    Full,
    /// One group at the longest filled length among the computed positions.
    Longest,
    /// Groups by filled length (up to [`MIN_BUCKET`], then powers of two), each at its longest.
    Buckets,
}

/// Windows filled up to this many slots share one group, so that a batch of short episodes runs
/// as one group: each group is one more pass through the core's libtorch calls, and splitting
/// 1-4 from 5-8 slots would save few slots.
const MIN_BUCKET: usize = 8;

/// The memory windows of a learner batch's computed output positions, in groups of one width.
///
/// Slot `k` of the window of output step `j` (of its sequence) is step `j - k` when that step
/// belongs to `j`'s episode and `k < T`; otherwise it is empty (its index points at `j` itself,
/// any valid step would do). The empty slots are always the oldest, so a window keeps its filled
/// slots when cut to its filled length; a group is cut to the longest filled length among its
/// windows.
#[derive(Debug)]
pub(super) struct WindowPlan {
    /// The steps some window reads (rows of the flattened `[R * S]` batch), ascending.
    pub(super) rows: Vec<i64>,
    /// Steps in the batch, R * S.
    pub(super) steps: usize,
    /// Groups of windows computed together.
    pub(super) groups: Vec<WindowGroup>,
    /// Where each computed position's output sits in the groups' outputs concatenated (`None`:
    /// one group, in order).
    pub(super) order: Option<Vec<i64>>,
}

/// Windows of one width.
#[derive(Debug)]
pub(super) struct WindowGroup {
    /// Its positions, as indices into the computed positions, ascending.
    pub(super) members: Vec<i64>,
    /// Slots per window.
    pub(super) width: usize,
    /// Gather indices `[members * width]` into the flattened `[R * S]` steps.
    pub(super) flat: Vec<i64>,
    /// The same into [`WindowPlan::rows`].
    pub(super) compact: Vec<i64>,
    /// Padding `[members * width]`, true = empty slot.
    pub(super) pad: Vec<bool>,
}

impl WindowPlan {
    /// The windows of memory `t` of the output positions `computed` (indices `i * (S - context) +
    /// j` into the output steps `context..S` of each sequence `i`) of a batch of sequences of `s`
    /// steps whose episode-start flags are `starts` (`R * S`, row-major).
    pub(super) fn new(
        starts: &[bool],
        s: usize,
        context: usize,
        t: usize,
        computed: &[i64],
        widths: Widths,
    ) -> Self {
        let outputs = s - context;
        // Each step's episode's first step, as a row of the flattened batch.
        let mut begin = vec![0; starts.len()];
        for (i, seq) in starts.chunks(s).enumerate() {
            let mut first = i * s;
            for (j, &start) in seq.iter().enumerate() {
                if start {
                    first = i * s + j;
                }
                begin[i * s + j] = first;
            }
        }
        // Each computed position's step (flattened) and its filled slots.
        let at: Vec<(usize, usize)> = computed
            .iter()
            .map(|&p| {
                let p = p as usize;
                let row = p / outputs * s + context + p % outputs;
                (row, (row - begin[row] + 1).min(t))
            })
            .collect();
        let key = |filled: usize| match widths {
            Widths::Full | Widths::Longest => 0,
            Widths::Buckets => filled.next_power_of_two().max(MIN_BUCKET),
        };
        let mut keys: Vec<usize> = at.iter().map(|&(_, filled)| key(filled)).collect();
        keys.sort_unstable();
        keys.dedup();
        let mut read = vec![false; starts.len()];
        for &(row, filled) in &at {
            read[row + 1 - filled..=row].iter_mut().for_each(|r| *r = true);
        }
        let mut compact = vec![0; starts.len()];
        let mut rows = Vec::new();
        for (step, _) in read.iter().enumerate().filter(|(_, &r)| r) {
            compact[step] = rows.len() as i64;
            rows.push(step as i64);
        }
        let groups: Vec<WindowGroup> = keys
            .into_iter()
            .map(|group| {
                let members: Vec<usize> = (0..at.len()).filter(|&m| key(at[m].1) == group).collect();
                let width = match widths {
                    Widths::Full => t,
                    _ => members.iter().map(|&m| at[m].1).max().unwrap_or(t),
                };
                let (mut flat, mut pad) = (Vec::new(), Vec::new());
                for &m in &members {
                    let (row, filled) = at[m];
                    for k in 0..width {
                        flat.push(if k < filled { row - k } else { row } as i64);
                        pad.push(k >= filled);
                    }
                }
                WindowGroup {
                    members: members.iter().map(|&m| m as i64).collect(),
                    width,
                    compact: flat.iter().map(|&x| compact[x as usize]).collect(),
                    flat,
                    pad,
                }
            })
            .collect();
        let order = (groups.len() > 1).then(|| {
            let mut order = vec![0; at.len()];
            for (place, &m) in groups.iter().flat_map(|g| &g.members).enumerate() {
                order[m as usize] = place as i64;
            }
            order
        });
        WindowPlan { rows, steps: starts.len(), groups, order }
    }

    /// Whether every step of the batch is read by some window.
    pub(super) fn reads_every_step(&self) -> bool {
        self.rows.len() == self.steps
    }

    /// The rows of `per_position` (one per computed position) that belong to `group`.
    pub(super) fn members_of(&self, group: &WindowGroup, per_position: &Tensor, device: Device) -> Tensor {
        match self.order {
            None => per_position.shallow_clone(),
            Some(_) => per_position.index_select(0, &ints(&group.members, device)),
        }
    }

    /// The groups' outputs (in group order) as one tensor in the order of the computed positions.
    pub(super) fn in_order(&self, mut outputs: Vec<Tensor>, device: Device) -> Tensor {
        match &self.order {
            Some(order) => Tensor::cat(&outputs, 0).index_select(0, &ints(order, device)),
            // One group (there is at least one computed position).
            None => outputs.pop().unwrap_or_else(|| unreachable!("a plan has one group per width")),
        }
    }
}

//! The agent's grid world: states, the nine actions' effects and the transition table.
//!
//! A state is (cell x, cell z, heading 0..8 in 45-degree steps clockwise from north, horizon index
//! 0..3 for -30 / 0 / +30 degrees). The reachable states are every orientation at every cell of the
//! largest connected group of walkable cells. States are numbered `cell * 24 + heading * 3 + horizon`
//! with cells in row-major order (z, then x); the table [N x 8] gives the next state of each non-Done
//! action, -1 where the action is blocked (the agent stays), exactly what the dataset stores.

use crate::scene::Scene;
use omt_common::action::Action;

/// Number of headings (45 degrees apart).
pub const HEADINGS: u8 = 8;
/// Camera horizons in degrees, by index (positive looks down, as in AI2-THOR).
pub const HORIZONS: [i32; 3] = [-30, 0, 30];
/// Index of the level horizon, where episodes start.
pub const LEVEL: u8 = 1;
/// Orientations per cell.
pub const PER_CELL: usize = HEADINGS as usize * HORIZONS.len();
/// Number of actions with a transition (all but Done).
pub const MOVES: usize = 8;

/// One agent state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct AgentState {
    /// Cell column (x = 0.5 * (x + 0.5) metres).
    pub x: i32,
    /// Cell row (z).
    pub z: i32,
    /// 0..8: 0 north (+z), 2 east (+x), 4 south, 6 west.
    pub heading: u8,
    /// 0..3: index into [`HORIZONS`].
    pub horizon: u8,
}

/// Errors naming a bad state.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum StateError {
    /// Not four comma-separated numbers, or values off their sets.
    #[error("bad state {0:?}: write x,z,rotation,horizon with rotation one of 0,45,..,315 and horizon -30, 0 or 30 (for example 3,4,90,0)")]
    Malformed(String),
    /// The cell is not one the agent can reach.
    #[error(
        "state {0:?} is off the walkable grid of {1}: pick a reachable cell (see `omt-sim map --scene {1}`)"
    )]
    OffGrid(String, String),
}

impl AgentState {
    /// Heading in degrees (AI2-THOR's rotation).
    pub fn rotation_degrees(&self) -> i32 {
        self.heading as i32 * 45
    }

    /// Horizon in degrees (positive looks down).
    pub fn horizon_degrees(&self) -> i32 {
        HORIZONS[self.horizon as usize % HORIZONS.len()]
    }

    /// Parses `x,z,rotation,horizon` (rotation in degrees, multiple of 45; horizon -30, 0 or 30).
    pub fn parse(text: &str) -> Result<AgentState, StateError> {
        let bad = || StateError::Malformed(text.to_string());
        let v: Vec<i32> =
            text.split(',').map(|p| p.trim().parse::<i32>()).collect::<Result<_, _>>().map_err(|_| bad())?;
        let [x, z, rot, hor] = v[..] else { return Err(bad()) };
        if rot.rem_euclid(45) != 0 || !(0..360).contains(&rot) {
            return Err(bad());
        }
        let horizon = HORIZONS.iter().position(|h| *h == hor).ok_or_else(bad)? as u8;
        Ok(AgentState { x, z, heading: (rot / 45) as u8, horizon })
    }

    /// The `x,z,rotation,horizon` text form.
    pub fn label(&self) -> String {
        format!("{},{},{},{}", self.x, self.z, self.rotation_degrees(), self.horizon_degrees())
    }

    /// The cell offset of one move in direction `heading` (0..8).
    pub fn delta(heading: u8) -> (i32, i32) {
        [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)][heading as usize % 8]
    }
}

/// The reachable states of a room and their transitions.
#[derive(Clone, Debug)]
pub struct World {
    cols: usize,
    rows: usize,
    cells: Vec<(i32, i32)>,
    cell_index: Vec<i32>,
    transitions: Vec<[i32; MOVES]>,
}

impl World {
    /// The world of a scene: the largest 4-connected group of walkable cells.
    pub fn new(scene: &Scene) -> World {
        World::from_walkable(&scene.walkable(), scene.cols, scene.rows)
    }

    /// The world of a walkable mask (`cols * rows`, row-major by z).
    pub fn from_walkable(walk: &[bool], cols: usize, rows: usize) -> World {
        let comp = largest_group(walk, cols, rows);
        let mut cells = Vec::new();
        let mut cell_index = vec![-1; cols * rows];
        for (k, inside) in comp.iter().enumerate() {
            if *inside {
                cell_index[k] = cells.len() as i32;
                cells.push(((k % cols) as i32, (k / cols) as i32));
            }
        }
        let mut w = World { cols, rows, cells, cell_index, transitions: Vec::new() };
        let n = w.num_states();
        w.transitions = (0..n)
            .map(|s| {
                let st = w.state(s);
                let mut row = [-1i32; MOVES];
                for (a, slot) in Action::ALL[..MOVES].iter().zip(row.iter_mut()) {
                    if let Some(next) = w.apply(st, *a) {
                        *slot = w.index(&next).map_or(-1, |i| i as i32);
                    }
                }
                row
            })
            .collect();
        w
    }

    /// Number of reachable states.
    pub fn num_states(&self) -> usize {
        self.cells.len() * PER_CELL
    }

    /// The reachable cells, in state order.
    pub fn cells(&self) -> &[(i32, i32)] {
        &self.cells
    }

    /// The state with index `i` (`i < num_states()`).
    pub fn state(&self, i: usize) -> AgentState {
        let (x, z) = self.cells[i / PER_CELL];
        let o = i % PER_CELL;
        AgentState { x, z, heading: (o / HORIZONS.len()) as u8, horizon: (o % HORIZONS.len()) as u8 }
    }

    /// The index of a state, or `None` when it is not reachable.
    pub fn index(&self, s: &AgentState) -> Option<usize> {
        if s.heading >= HEADINGS || s.horizon as usize >= HORIZONS.len() || !self.reachable(s.x, s.z) {
            return None;
        }
        let c = self.cell_index[s.z as usize * self.cols + s.x as usize] as usize;
        Some(c * PER_CELL + s.heading as usize * HORIZONS.len() + s.horizon as usize)
    }

    /// Whether cell `(x, z)` is reachable.
    pub fn reachable(&self, x: i32, z: i32) -> bool {
        x >= 0
            && z >= 0
            && (x as usize) < self.cols
            && (z as usize) < self.rows
            && self.cell_index[z as usize * self.cols + x as usize] >= 0
    }

    /// The transition table [N x 8] for actions 0..8 (Done excluded); -1 = blocked.
    pub fn transitions(&self) -> &[[i32; MOVES]] {
        &self.transitions
    }

    /// The state index after `action` from state `i`: the same index when blocked or Done.
    pub fn next(&self, i: usize, action: Action) -> usize {
        match action {
            Action::Done => i,
            a => {
                let t = self.transitions[i][a as usize];
                if t < 0 {
                    i
                } else {
                    t as usize
                }
            }
        }
    }

    /// What `action` does to `s`, or `None` when it is blocked (a wall, furniture, a cut corner, a
    /// horizon limit) or is Done.
    pub fn apply(&self, s: AgentState, action: Action) -> Option<AgentState> {
        let turn = |k: u8| (s.heading + k) % HEADINGS;
        let dir = match action {
            Action::MoveAhead => turn(0),
            Action::MoveRight => turn(2),
            Action::MoveBack => turn(4),
            Action::MoveLeft => turn(6),
            Action::RotateRight => return Some(AgentState { heading: turn(1), ..s }),
            Action::RotateLeft => return Some(AgentState { heading: turn(7), ..s }),
            Action::LookUp => return (s.horizon > 0).then(|| AgentState { horizon: s.horizon - 1, ..s }),
            Action::LookDown => {
                return ((s.horizon as usize) < HORIZONS.len() - 1)
                    .then(|| AgentState { horizon: s.horizon + 1, ..s })
            }
            Action::Done => return None,
        };
        let (dx, dz) = AgentState::delta(dir);
        let (nx, nz) = (s.x + dx, s.z + dz);
        // A diagonal step may not cut a corner: both cells beside it must be free too.
        let corner_ok =
            dx == 0 || dz == 0 || (self.reachable(s.x + dx, s.z) && self.reachable(s.x, s.z + dz));
        (self.reachable(nx, nz) && corner_ok).then_some(AgentState { x: nx, z: nz, ..s })
    }

    /// Grid size (columns, rows).
    pub fn size(&self) -> (usize, usize) {
        (self.cols, self.rows)
    }
}

/// Fewest actions from every state to any goal state (breadth-first search backwards over the
/// transition table); -1 where no goal can be reached.
pub fn goal_distances(transitions: &[[i32; MOVES]], goal: &[bool]) -> Vec<i32> {
    let n = transitions.len();
    let mut preds: Vec<Vec<u32>> = vec![Vec::new(); n];
    for (s, row) in transitions.iter().enumerate() {
        for &t in row {
            if t >= 0 && t as usize != s {
                preds[t as usize].push(s as u32);
            }
        }
    }
    let mut dist = vec![-1i32; n];
    let mut queue = std::collections::VecDeque::new();
    for (s, g) in goal.iter().enumerate() {
        if *g {
            dist[s] = 0;
            queue.push_back(s);
        }
    }
    while let Some(s) = queue.pop_front() {
        for &p in &preds[s] {
            if dist[p as usize] < 0 {
                dist[p as usize] = dist[s] + 1;
                queue.push_back(p as usize);
            }
        }
    }
    dist
}

/// The largest 4-connected group of true cells, as a mask.
fn largest_group(w: &[bool], cols: usize, rows: usize) -> Vec<bool> {
    let mut label = vec![usize::MAX; w.len()];
    let mut sizes = Vec::new();
    for s in 0..w.len() {
        if !w[s] || label[s] != usize::MAX {
            continue;
        }
        let id = sizes.len();
        let mut stack = vec![s];
        label[s] = id;
        let mut n = 0;
        while let Some(k) = stack.pop() {
            n += 1;
            let (i, j) = ((k % cols) as i32, (k / cols) as i32);
            for (dx, dz) in [(0, 1), (1, 0), (0, -1), (-1, 0)] {
                let (a, b) = (i + dx, j + dz);
                if a >= 0 && b >= 0 && (a as usize) < cols && (b as usize) < rows {
                    let q = b as usize * cols + a as usize;
                    if w[q] && label[q] == usize::MAX {
                        label[q] = id;
                        stack.push(q);
                    }
                }
            }
        }
        sizes.push(n);
    }
    // Ties go to the first group in row-major order, so the choice is deterministic.
    let best = (0..sizes.len()).max_by_key(|&i| (sizes[i], usize::MAX - i));
    label.iter().map(|l| Some(*l) == best).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 5x5 open room with one blocked cell at (3, 2).
    fn room() -> World {
        let mut walk = vec![true; 25];
        walk[2 * 5 + 3] = false;
        World::from_walkable(&walk, 5, 5)
    }

    fn st(x: i32, z: i32, heading: u8) -> AgentState {
        AgentState { x, z, heading, horizon: LEVEL }
    }

    #[test]
    fn moves_at_every_heading() {
        let w = room();
        let expect = [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)];
        for h in 0..8u8 {
            let s = st(1, 1, h);
            let (dx, dz) = expect[h as usize];
            assert_eq!(w.apply(s, Action::MoveAhead), Some(st(1 + dx, 1 + dz, h)), "ahead at {h}");
            let (bx, bz) = expect[((h + 4) % 8) as usize];
            assert_eq!(w.apply(s, Action::MoveBack), Some(st(1 + bx, 1 + bz, h)), "back at {h}");
            let (rx, rz) = expect[((h + 2) % 8) as usize];
            assert_eq!(w.apply(s, Action::MoveRight), Some(st(1 + rx, 1 + rz, h)), "right at {h}");
            let (lx, lz) = expect[((h + 6) % 8) as usize];
            assert_eq!(w.apply(s, Action::MoveLeft), Some(st(1 + lx, 1 + lz, h)), "left at {h}");
            assert_eq!(w.apply(s, Action::RotateRight).unwrap().heading, (h + 1) % 8);
            assert_eq!(w.apply(s, Action::RotateLeft).unwrap().heading, (h + 7) % 8);
        }
    }

    #[test]
    fn blocked_moves_stay() {
        let w = room();
        // Into the blocked cell, off the grid, and a diagonal cutting the blocked cell's corner.
        let i = w.index(&st(2, 2, 2)).unwrap();
        assert_eq!(w.transitions()[i][Action::MoveAhead as usize], -1);
        assert_eq!(w.next(i, Action::MoveAhead), i);
        let edge = w.index(&st(0, 0, 4)).unwrap();
        assert_eq!(w.next(edge, Action::MoveAhead), edge);
        assert_eq!(w.apply(st(2, 1, 1), Action::MoveAhead), None, "corner of (3, 2) cut");
        assert_eq!(w.apply(st(2, 3, 3), Action::MoveAhead), None, "corner of (3, 2) cut");
        assert_eq!(w.apply(st(1, 1, 1), Action::MoveAhead), Some(st(2, 2, 1)));
        assert_eq!(w.next(i, Action::Done), i);
    }

    #[test]
    fn horizon_limits() {
        let w = room();
        let up = AgentState { horizon: 0, ..st(1, 1, 0) };
        let down = AgentState { horizon: 2, ..st(1, 1, 0) };
        assert_eq!(w.apply(up, Action::LookUp), None);
        assert_eq!(w.apply(down, Action::LookDown), None);
        assert_eq!(w.apply(st(1, 1, 0), Action::LookUp), Some(up));
        assert_eq!(w.apply(st(1, 1, 0), Action::LookDown), Some(down));
        assert_eq!(up.horizon_degrees(), -30);
        assert_eq!(down.horizon_degrees(), 30);
    }

    #[test]
    fn states_round_trip_and_table_matches_apply() {
        let w = room();
        assert_eq!(w.num_states(), 24 * 24);
        for i in 0..w.num_states() {
            let s = w.state(i);
            assert_eq!(w.index(&s), Some(i));
            for a in &Action::ALL[..MOVES] {
                let t = w.transitions()[i][*a as usize];
                assert_eq!(w.apply(s, *a).map(|n| w.index(&n).unwrap() as i32).unwrap_or(-1), t);
            }
        }
        assert_eq!(w.index(&st(3, 2, 0)), None);
    }

    #[test]
    fn only_the_largest_group_is_reachable() {
        // Two groups: 3 cells on the left, 1 on the right, split by a blocked column.
        let walk = [true, false, true, true, false, false, true, false, false];
        let w = World::from_walkable(&walk, 3, 3);
        assert!(w.reachable(0, 0) && w.reachable(0, 2));
        assert!(!w.reachable(2, 0));
    }

    #[test]
    fn parse_states_and_reject_bad_ones() {
        assert_eq!(AgentState::parse("3,4,90,30"), Ok(AgentState { x: 3, z: 4, heading: 2, horizon: 2 }));
        assert_eq!(AgentState::parse("3,4,90,30").unwrap().label(), "3,4,90,30");
        for bad in ["3,4,10,0", "3,4,90", "a,b,c,d", "3,4,90,15", "3,4,360,0"] {
            let e = AgentState::parse(bad).unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("rotation"), "{e}");
        }
    }

    /// Plain BFS over `apply`, to check the table-based distances.
    fn bfs_from(w: &World, start: usize, goal: &[bool]) -> i32 {
        let mut dist = vec![-1; w.num_states()];
        let mut q = std::collections::VecDeque::from([start]);
        dist[start] = 0;
        while let Some(s) = q.pop_front() {
            if goal[s] {
                return dist[s];
            }
            for a in &Action::ALL[..MOVES] {
                if let Some(n) = w.apply(w.state(s), *a) {
                    let k = w.index(&n).unwrap();
                    if dist[k] < 0 {
                        dist[k] = dist[s] + 1;
                        q.push_back(k);
                    }
                }
            }
        }
        -1
    }

    #[test]
    fn goal_distances_match_forward_bfs() {
        // An L-shaped corridor with a pillar.
        let mut walk = vec![true; 4 * 6];
        for z in 0..4 {
            walk[z * 4 + 2] = false;
            walk[z * 4 + 3] = false;
        }
        walk[4 * 4 + 1] = false;
        let w = World::from_walkable(&walk, 4, 6);
        // Goal: facing east at cell (3, 5), level.
        let goal: Vec<bool> = (0..w.num_states()).map(|i| w.state(i) == st(3, 5, 2)).collect();
        let d = goal_distances(w.transitions(), &goal);
        for (s, ds) in d.iter().enumerate() {
            assert_eq!(*ds, bfs_from(&w, s, &goal), "state {:?}", w.state(s));
        }
        // From (0, 0) facing north: 5 moves up... at least the Manhattan-like bound.
        assert!(d[w.index(&st(0, 0, 0)).unwrap()] >= 5);
        // An unreachable goal gives -1 everywhere.
        assert!(goal_distances(w.transitions(), &vec![false; w.num_states()]).iter().all(|v| *v == -1));
    }
}

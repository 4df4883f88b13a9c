//! The fixed sizes of an observation, the one place they are written: the target's word vector and the
//! object context grid. (The scene feature's size is not fixed: it comes from the dataset.)
//!
//! The wire checks messages against them, the sim writes grids and word vectors of these sizes, and the
//! models take them as input shapes ([`shape`] holds the same numbers as the `i64` that tch takes).

/// Length of a word vector: the target input and every object's row of the word-vector table (the
/// 300-d vectors of `docs/paper.md`), and the Transformer's `d_model`.
pub const WORD_DIM: usize = 300;

/// Side of the object context grid (16 x 16 cells, row-major `[y][x]`).
pub const GRID_SIDE: usize = 16;

/// Cells of the object context grid.
pub const GRID_CELLS: usize = GRID_SIDE * GRID_SIDE;

/// The sizes above as tensor dimensions.
pub mod shape {
    /// [`super::WORD_DIM`] as a tensor dimension.
    pub const WORD_DIM: i64 = super::WORD_DIM as i64;
    /// [`super::GRID_SIDE`] as a tensor dimension.
    pub const GRID_SIDE: i64 = super::GRID_SIDE as i64;
}

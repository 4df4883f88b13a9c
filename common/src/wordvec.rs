//! The 300-d word vectors of the 147 object names, which the target input and the object context
//! grid are built from.
//!
//! The table is generated once by `deploy/make_word_vectors.py` from spaCy's `en_core_web_md`
//! (CamelCase split, mean of the word vectors, L2-normalised) and compiled into the binary, so every
//! process agrees on it without a file to ship. `common/data/word_vectors.txt` lists, per id, the
//! words that were used, and a test checks it against [`OBJECT_NAMES`].

use crate::dims::WORD_DIM;
use crate::objects::{ObjectId, NUM_OBJECTS, OBJECT_NAMES};

const RAW: &[u8] = include_bytes!("../data/word_vectors.f32");
const NAMES_CHECK: &str = include_str!("../data/word_vectors.txt");

/// Errors reading the compiled-in table (only a mis-generated `common/data/` can cause them).
#[derive(Debug, thiserror::Error)]
pub enum WordVecError {
    /// The raw table has the wrong length.
    #[error("common/data/word_vectors.f32 holds {found} bytes, expected {expected} (147 x 300 f32): rerun deploy/make_word_vectors.py")]
    Size { found: usize, expected: usize },
    /// The names file disagrees with the object vocabulary.
    #[error("common/data/word_vectors.txt line {line} names {found:?}, expected id {line} {expected:?}: rerun deploy/make_word_vectors.py")]
    Name { line: usize, found: String, expected: &'static str },
    /// A row is not unit length.
    #[error("word vector of {name} has norm {norm}, expected 1: rerun deploy/make_word_vectors.py")]
    Norm { name: &'static str, norm: f32 },
}

/// The word-vector table, rows in object-id order.
#[derive(Clone, Debug)]
pub struct WordVectors {
    rows: Vec<[f32; WORD_DIM]>,
}

impl WordVectors {
    /// Decodes and validates the compiled-in table (size, names, unit norms).
    pub fn load() -> Result<WordVectors, WordVecError> {
        let expected = NUM_OBJECTS * WORD_DIM * 4;
        if RAW.len() != expected {
            return Err(WordVecError::Size { found: RAW.len(), expected });
        }
        for (line, (text, name)) in NAMES_CHECK.lines().zip(OBJECT_NAMES).enumerate() {
            let mut parts = text.split(' ');
            let id_ok = parts.next() == Some(line.to_string().as_str());
            let found = parts.next().unwrap_or("");
            if !id_ok || found != name {
                return Err(WordVecError::Name { line, found: text.to_string(), expected: name });
            }
        }
        let mut rows = vec![[0f32; WORD_DIM]; NUM_OBJECTS];
        for (i, row) in rows.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                let at = (i * WORD_DIM + j) * 4;
                *v = f32::from_le_bytes([RAW[at], RAW[at + 1], RAW[at + 2], RAW[at + 3]]);
            }
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            if (norm - 1.0).abs() > 1e-4 {
                return Err(WordVecError::Norm { name: OBJECT_NAMES[i], norm });
            }
        }
        Ok(WordVectors { rows })
    }

    /// The table shared by the process, validated on first use.
    ///
    /// # Panics
    /// When the compiled-in table is malformed, which the unit tests of this module rule out for
    /// any build that passed them.
    pub fn global() -> &'static WordVectors {
        static TABLE: std::sync::OnceLock<WordVectors> = std::sync::OnceLock::new();
        TABLE.get_or_init(|| match WordVectors::load() {
            Ok(t) => t,
            Err(e) => panic!("{e}"),
        })
    }

    /// The unit vector of object `id`, or `None` for an id outside the vocabulary.
    pub fn get(&self, id: ObjectId) -> Option<&[f32; WORD_DIM]> {
        self.rows.get(id as usize)
    }

    /// Cosine similarity of two objects (a dot product: rows are unit length); 0 for unknown ids.
    pub fn cosine(&self, a: ObjectId, b: ObjectId) -> f32 {
        match (self.get(a), self.get(b)) {
            (Some(x), Some(y)) => x.iter().zip(y).map(|(p, q)| p * q).sum(),
            _ => 0.0,
        }
    }

    /// The whole table as one row-major [147 x 300] slice.
    pub fn as_flat(&self) -> &[f32] {
        self.rows.as_flattened()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::object_id;

    #[test]
    fn table_loads_and_matches_the_vocabulary() {
        let t = WordVectors::load().expect("valid table");
        assert_eq!(t.as_flat().len(), NUM_OBJECTS * WORD_DIM);
        let id = |n| object_id(n).expect("known name");
        assert!((t.cosine(id("Bowl"), id("Bowl")) - 1.0).abs() < 1e-5);
        // Related names are closer than unrelated ones.
        assert!(t.cosine(id("Lamp"), id("FloorLamp")) > t.cosine(id("Lamp"), id("Toilet")));
        assert!(t.cosine(id("Mug"), id("Cup")) > t.cosine(id("Mug"), id("Bed")));
        assert!(t.get(NUM_OBJECTS as ObjectId).is_none());
    }
}

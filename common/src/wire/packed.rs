//! Numeric arrays on the wire as one little-endian byte string each (`#[serde(with = ...)]`), instead
//! of serde's element-by-element sequence.
//!
//! The weights (about 10 MB for OMT) and a rollout's observations are almost all of what omt sends.
//! As sequences, bincode writes and reads them one value at a time through its size-limit checks;
//! as a byte string it copies them in one pass, and decoding from a payload slice reads the bytes
//! where they lie. The layout is the array's values in little-endian order behind bincode's length
//! prefix, which counts bytes: a length that is not a whole number of values is a malformed message.

use serde::de::{self, Visitor};
use serde::{Deserializer, Serializer};

/// A fixed-size number that travels as its little-endian bytes.
pub trait Packed: Copy + Default {
    /// Bytes per value.
    const SIZE: usize;
    /// What a length error calls the value.
    const NAME: &'static str;
    /// The value of `SIZE` little-endian bytes (big-endian machines; little-endian ones copy the bytes
    /// into the values' memory as they are).
    #[cfg_attr(target_endian = "little", allow(dead_code))]
    fn from_le(bytes: &[u8]) -> Self;
    /// Appends the value's little-endian bytes (big-endian machines; little-endian ones copy the
    /// values' memory as it is).
    #[cfg_attr(target_endian = "little", allow(dead_code))]
    fn push_le(self, out: &mut Vec<u8>);
}

impl Packed for f32 {
    const SIZE: usize = 4;
    const NAME: &'static str = "f32";
    fn from_le(b: &[u8]) -> Self {
        f32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
    fn push_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl Packed for u16 {
    const SIZE: usize = 2;
    const NAME: &'static str = "u16";
    fn from_le(b: &[u8]) -> Self {
        u16::from_le_bytes([b[0], b[1]])
    }
    fn push_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

/// Serializes `values` as one byte string of their little-endian bytes.
pub fn serialize<T: Packed, S: Serializer>(values: &[T], serializer: S) -> Result<S::Ok, S::Error> {
    #[cfg(target_endian = "little")]
    {
        // SAFETY: `Packed` is implemented for f32 and u16 only: plain numbers without padding, every
        // bit pattern a valid u8, and u8 has alignment 1; the slice covers exactly the values' memory
        // and lives as long as `values`. On a little-endian machine that memory is the wire layout.
        let bytes = unsafe {
            std::slice::from_raw_parts(values.as_ptr().cast::<u8>(), std::mem::size_of_val(values))
        };
        serializer.serialize_bytes(bytes)
    }
    #[cfg(not(target_endian = "little"))]
    {
        let mut bytes = Vec::with_capacity(values.len() * T::SIZE);
        for &v in values {
            v.push_le(&mut bytes);
        }
        serializer.serialize_bytes(&bytes)
    }
}

/// Deserializes what [`serialize`] wrote.
pub fn deserialize<'de, T: Packed, D: Deserializer<'de>>(deserializer: D) -> Result<Vec<T>, D::Error> {
    deserializer.deserialize_bytes(PackedVisitor(std::marker::PhantomData))
}

/// The values of `bytes` (a whole number of values).
fn from_le_bytes<T: Packed>(bytes: &[u8]) -> Vec<T> {
    let n = bytes.len() / T::SIZE;
    #[cfg(target_endian = "little")]
    {
        let mut values = vec![T::default(); n];
        // SAFETY: `values` owns `n * T::SIZE` bytes of plain numbers (f32 or u16: no padding, every
        // bit pattern valid), `bytes` holds at least that many, and the two do not overlap (a fresh
        // allocation). On a little-endian machine the wire layout is the values' memory.
        unsafe {
            std::ptr::copy_nonoverlapping(bytes.as_ptr(), values.as_mut_ptr().cast::<u8>(), n * T::SIZE);
        }
        values
    }
    #[cfg(not(target_endian = "little"))]
    {
        bytes.chunks_exact(T::SIZE).map(T::from_le).collect()
    }
}

struct PackedVisitor<T>(std::marker::PhantomData<T>);

impl<T: Packed> Visitor<'_> for PackedVisitor<T> {
    type Value = Vec<T>;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "a byte string of little-endian {} values", T::NAME)
    }

    fn visit_bytes<E: de::Error>(self, bytes: &[u8]) -> Result<Vec<T>, E> {
        if bytes.len() % T::SIZE != 0 {
            return Err(E::invalid_length(bytes.len(), &self));
        }
        Ok(from_le_bytes(bytes))
    }

    fn visit_byte_buf<E: de::Error>(self, bytes: Vec<u8>) -> Result<Vec<T>, E> {
        self.visit_bytes(&bytes)
    }
}

#[cfg(test)]
mod tests {
    use serde::{Deserialize, Serialize};

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct Both {
        #[serde(with = "super")]
        floats: Vec<f32>,
        #[serde(with = "super")]
        halves: Vec<u16>,
    }

    fn options() -> impl bincode::Options {
        use bincode::Options;
        bincode::DefaultOptions::new().with_fixint_encoding().with_little_endian()
    }

    #[test]
    fn values_round_trip_bit_for_bit_as_little_endian_bytes() {
        use bincode::Options;
        let both = Both {
            floats: vec![0.0, -0.0, 1.5, f32::MIN_POSITIVE / 2.0, f32::MAX, -7.25e-3],
            halves: vec![0, 1, 0x3c00, 0xffff],
        };
        let bytes = options().serialize(&both).expect("serializes");
        // Length prefix in bytes (u64), then the values' little-endian bytes.
        assert_eq!(&bytes[..8], &24u64.to_le_bytes());
        assert_eq!(&bytes[8 + 8..8 + 12], &1.5f32.to_le_bytes());
        assert_eq!(&bytes[32..40], &8u64.to_le_bytes());
        assert_eq!(&bytes[40 + 4..40 + 6], &0x3c00u16.to_le_bytes());
        let back: Both = options().deserialize(&bytes).expect("deserializes");
        assert_eq!(
            back.floats.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            both.floats.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(back, both);
    }

    #[test]
    fn a_length_that_is_no_whole_number_of_values_is_an_error() {
        use bincode::Options;
        let mut bytes =
            options().serialize(&Both { floats: vec![1.0, 2.0], halves: vec![] }).expect("serializes");
        // Claim 7 bytes of floats: the visitor sees 7, not a multiple of 4.
        bytes[..8].copy_from_slice(&7u64.to_le_bytes());
        let e = options().deserialize::<Both>(&bytes).expect_err("7 bytes are no f32 array");
        assert!(e.to_string().contains("little-endian f32"), "{e}");
    }
}

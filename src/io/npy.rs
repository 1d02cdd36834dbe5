//! NumPy `.npy` files (format version 1.0): what a run hands to Python.
//!
//! A `.npy` file is a 10-byte preamble (`\x93NUMPY`, version 1.0, the header's length as a
//! little-endian `u16`), a Python-literal header `{'descr': '<f8', 'fortran_order': False,
//! 'shape': (rows, cols), }` padded with spaces to a multiple of 64 bytes and ended by `\n`,
//! then the array's bytes. The data start on a 64-byte boundary, so
//! `np.load(path, mmap_mode="r")` maps the file without copying. Arrays are written
//! little-endian whatever the machine, in C order, or in Fortran order where the array is
//! column-major already (the eigenvectors), so nothing is transposed on either side.

use std::io::{Read, Write};
use std::path::Path;

use crate::error::{Error, IoContext, Result};

/// The element types a run writes, with their NumPy type strings.
pub trait Element: Copy {
    /// The NumPy `descr`: `<f8`, `<f4`, `<i4`, `<u4`.
    const DESCR: &'static str;
    /// Little-endian bytes.
    fn put(self, out: &mut Vec<u8>);
    /// From little-endian bytes (exactly `size_of::<Self>()`).
    fn take(b: &[u8]) -> Self;
}

macro_rules! element {
    ($t:ty, $d:expr) => {
        impl Element for $t {
            const DESCR: &'static str = $d;
            fn put(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            fn take(b: &[u8]) -> Self {
                <$t>::from_le_bytes(b.try_into().expect("exact element size"))
            }
        }
    };
}
element!(f64, "<f8");
element!(f32, "<f4");
element!(i32, "<i4");
element!(u32, "<u4");
element!(i64, "<i8");

/// Memory order of a 2-D array's elements.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// Row-major (NumPy's default).
    C,
    /// Column-major.
    Fortran,
}

const MAGIC: &[u8] = b"\x93NUMPY";

/// The preamble and header of an array of `descr` with `shape`, padded so that the data
/// start at a multiple of 64 bytes.
pub(crate) fn header(descr: &str, shape: &[usize], order: Order) -> Vec<u8> {
    let dims = match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let fortran = if order == Order::Fortran {
        "True"
    } else {
        "False"
    };
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': {fortran}, 'shape': {dims}, }}");
    let unpadded = MAGIC.len() + 4 + dict.len() + 1;
    dict.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    dict.push('\n');
    let mut out = Vec::with_capacity(MAGIC.len() + 4 + dict.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out
}

/// Write `data` as an array of `shape` (its product must be `data.len()`) to `path`,
/// atomically.
///
/// # Errors
/// [`Error::Io`].
///
/// # Panics
/// When the shape does not hold `data.len()` elements (a caller bug).
pub fn write<T: Element>(path: &Path, shape: &[usize], order: Order, data: &[T]) -> Result<()> {
    assert_eq!(
        shape.iter().product::<usize>(),
        data.len(),
        "shape {shape:?} for {} elements",
        data.len()
    );
    let head = header(T::DESCR, shape, order);
    crate::io::atomic::write_atomic(path, |w| {
        w.write_all(&head).at(path)?;
        let mut buf = Vec::with_capacity(1 << 16);
        for chunk in data.chunks(8192) {
            buf.clear();
            chunk.iter().for_each(|&v| v.put(&mut buf));
            w.write_all(&buf).at(path)?;
        }
        Ok(())
    })
}

/// An array read back: its shape, order and elements in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array<T> {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Memory order of the elements.
    pub order: Order,
    /// The elements.
    pub data: Vec<T>,
}

/// Read a `.npy` file of element type `T` (version 1.0 or 2.0, little-endian).
///
/// # Errors
/// [`Error::Corrupt`] naming what does not match; [`Error::Io`].
pub fn read<T: Element>(path: &Path) -> Result<Array<T>> {
    let mut bytes = vec![];
    std::fs::File::open(path)
        .at(path)?
        .read_to_end(&mut bytes)
        .at(path)?;
    let bad = |why: &str| Error::corrupt(path, format!("not a .npy file of {}: {why}", T::DESCR));
    if !bytes.starts_with(MAGIC) || bytes.len() < 10 {
        return Err(bad("no \\x93NUMPY preamble"));
    }
    let (len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize,
            12,
        ),
        _ => return Err(bad("unknown format version")),
    };
    let dict = bytes
        .get(start..start + len)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| bad("truncated header"))?;
    if !dict.contains(&format!("'descr': '{}'", T::DESCR)) {
        return Err(bad(&format!("header {}", dict.trim())));
    }
    let order = if dict.contains("'fortran_order': True") {
        Order::Fortran
    } else {
        Order::C
    };
    let shape: Vec<usize> = dict
        .split("'shape': (")
        .nth(1)
        .and_then(|r| r.split(')').next())
        .ok_or_else(|| bad("no shape"))?
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(|d| d.parse().map_err(|_| bad("shape is not integers")))
        .collect::<Result<_>>()?;
    let size = std::mem::size_of::<T>();
    let body = &bytes[start + len..];
    let count: usize = shape.iter().product();
    if body.len() != count * size {
        return Err(bad(&format!(
            "{} bytes of data for shape {shape:?}",
            body.len()
        )));
    }
    Ok(Array {
        shape,
        order,
        data: body.chunks_exact(size).map(T::take).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn header_follows_the_format_and_aligns_the_data() {
        for shape in [
            vec![0],
            vec![7],
            vec![3, 4],
            vec![123_456, 300],
            vec![2, 3, 4],
        ] {
            let h = header("<f8", &shape, Order::C);
            assert_eq!(h.len() % 64, 0, "{shape:?}");
            assert_eq!(&h[..8], b"\x93NUMPY\x01\x00");
            let len = u16::from_le_bytes([h[8], h[9]]) as usize;
            assert_eq!(10 + len, h.len());
            let dict = std::str::from_utf8(&h[10..]).unwrap();
            assert!(dict.ends_with('\n'));
            assert!(dict.starts_with("{'descr': '<f8', 'fortran_order': False, 'shape': ("));
        }
        let one = header("<u4", &[5], Order::Fortran);
        let dict = std::str::from_utf8(&one[10..]).unwrap();
        assert!(
            dict.contains("'shape': (5,)") && dict.contains("True"),
            "{dict}"
        );
    }

    #[test]
    fn arrays_round_trip_in_every_type_and_order() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (r, c) = (17, 5);
        let f: Vec<f64> = (0..r * c).map(|_| rng.random::<f64>() - 0.5).collect();
        let p = dir.path().join("a.npy");
        write(&p, &[r, c], Order::Fortran, &f).unwrap();
        let back = read::<f64>(&p).unwrap();
        assert_eq!(
            (back.shape, back.order, back.data),
            (vec![r, c], Order::Fortran, f)
        );
        let g: Vec<f32> = (0..9).map(|i| i as f32 * 0.25).collect();
        write(&p, &[9], Order::C, &g).unwrap();
        assert_eq!(read::<f32>(&p).unwrap().data, g);
        let i: Vec<i32> = vec![-1, 0, 7, i32::MAX, i32::MIN];
        write(&p, &[5], Order::C, &i).unwrap();
        assert_eq!(read::<i32>(&p).unwrap().data, i);
        let u: Vec<u32> = vec![0, 1, u32::MAX];
        write(&p, &[3, 1], Order::C, &u).unwrap();
        assert_eq!(read::<u32>(&p).unwrap().shape, vec![3, 1]);
        // The wrong type is refused, naming it.
        let e = read::<f64>(&p).unwrap_err().to_string();
        assert!(e.contains("<f8") && e.contains("<u4"), "{e}");
    }
}

//! Data movement for work split by blocks over the ranks ([`super::owner`]): each rank
//! computes the blocks it owns and every rank gets every block back, in block order. Pure
//! data movement, so results are bit-identical for any number of ranks.

use super::{owner, Comm};

/// Vertices (or rows) per block of the rank split: block `b` belongs to rank
/// [`crate::cluster::owner`]`(b, size)`.
/// Unit tests use small blocks so that their small inputs spread over several ranks.
pub const SPLIT_BLOCK: usize = if cfg!(test) { 64 } else { 1024 };

/// Rows `0..rows` of `width` values each, computed in blocks of [`SPLIT_BLOCK`] rows by their
/// owning ranks (`f(range)` returns the `range.len() × width` values of a block) and gathered:
/// every rank returns all `rows × width` values. With one rank, `f(0..rows)`.
pub fn split_rows<F: Fn(std::ops::Range<usize>) -> Vec<f64>>(
    comm: &dyn Comm,
    rows: usize,
    width: usize,
    f: F,
) -> Vec<f64> {
    if comm.size() == 1 {
        return f(0..rows);
    }
    let blocks = rows.div_ceil(SPLIT_BLOCK);
    let range = |b: usize| b * SPLIT_BLOCK..((b + 1) * SPLIT_BLOCK).min(rows);
    let lens: Vec<usize> = (0..blocks).map(|b| range(b).len() * width).collect();
    let mine = (0..blocks)
        .filter(|&b| owner(b, comm.size()) == comm.rank())
        .flat_map(|b| {
            let v = f(range(b));
            assert_eq!(v.len(), lens[b], "split_rows: a block of the wrong length");
            v
        })
        .collect();
    gather_owned(comm, &lens, mine).concat()
}

/// Items `0..lens.len()` (item `i` is `lens[i]` values, owned by rank
/// [`owner`]`(i, size)`), each rank holding its own items concatenated in order in `local`:
/// every item's values, on every rank. Pure data movement, so exact.
pub fn gather_owned(comm: &dyn Comm, lens: &[usize], local: Vec<f64>) -> Vec<Vec<f64>> {
    let size = comm.size();
    let mut counts = vec![0usize; size];
    for (i, &l) in lens.iter().enumerate() {
        counts[owner(i, size)] += l;
    }
    assert_eq!(counts[comm.rank()], local.len(), "gather_owned: own length");
    let all = if size == 1 {
        local
    } else {
        comm.allgatherv_f64(&local, &counts)
    };
    // Rank r's items start at the sum of the counts before it, in item order.
    let mut cursor: Vec<usize> = counts
        .iter()
        .scan(0, |acc, &c| {
            let start = *acc;
            *acc += c;
            Some(start)
        })
        .collect();
    lens.iter()
        .enumerate()
        .map(|(i, &l)| {
            let r = owner(i, size);
            let item = all[cursor[r]..cursor[r] + l].to_vec();
            cursor[r] += l;
            item
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_rows_and_gather_owned_reassemble_in_order() {
        for size in 1..=3 {
            let rows = 5 * SPLIT_BLOCK + 7;
            let out = crate::cluster::threads::run_ranks(size, |comm| {
                let flat = split_rows(comm.as_ref(), rows, 2, |r| {
                    r.flat_map(|i| [i as f64, -(i as f64)]).collect()
                });
                let lens = [3, 0, 2, 4];
                let local: Vec<f64> = (0..4)
                    .filter(|&i| owner(i, comm.size()) == comm.rank())
                    .flat_map(|i| vec![i as f64; lens[i]])
                    .collect();
                (flat, gather_owned(comm.as_ref(), &lens, local))
            });
            let want: Vec<f64> = (0..rows).flat_map(|i| [i as f64, -(i as f64)]).collect();
            for (flat, items) in out {
                assert_eq!(flat, want);
                assert_eq!(
                    items,
                    vec![vec![0.0; 3], vec![], vec![2.0; 2], vec![3.0; 4]]
                );
            }
        }
    }
}

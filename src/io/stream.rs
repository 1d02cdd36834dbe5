//! Clouds read a block of points at a time, for stage `ingest`: whatever the file's size, a
//! pass over it holds one block of decoded points and hands the file's pages back as it goes.
//!
//! | input | stream | passes cheap to repeat |
//! |---|---|---|
//! | binary PLY, fixed-size vertex records | [`ply::VertexStream`](super::ply::VertexStream): mapped, records found by offset | yes: decoding is a copy |
//! | binary PLY, lists in the vertex records | [`ply::VertexStream`](super::ply::VertexStream): mapped, records walked in order | no: every record is walked |
//! | ascii PLY | [`ply::VertexStream`](super::ply::VertexStream): mapped, lines walked in order | no: parsing floats is the cost |
//! | LAS, LAZ | [`las::LasStream`](super::las::LasStream): the `las` crate's reader, in order | no: LAZ decompresses |
//! | text (`.xyz` `.pts` `.txt` `.csv`) | [`text::TextStream`](super::text::TextStream): mapped, lines parsed in parallel pieces | no: parsing floats is the cost |
//! | E57 | [`e57::E57Stream`](super::e57::E57Stream): the `e57` crate's reader, scan by scan, each point with its scan's index | no: records are bit-packed and compressed |
//!
//! Each stream validates a block as the whole-file reader validates the cloud (the text, LAS
//! and E57 whole-file readers *are* their streams, collected), so both give the same points
//! and the same error for a file with one bad value.

use std::path::Path;

use super::{e57, kind_of, las, ply, text, Kind};
use crate::data::Vec3;
use crate::error::Result;

/// One block of decoded points, absolute coordinates.
pub(crate) struct VertexBlock {
    /// Positions as in the file.
    pub(crate) positions: Vec<Vec3>,
    /// Unit normals, when the file has them.
    pub(crate) normals: Option<Vec<Vec3>>,
    /// The extra scalar properties ([`CloudStream::extra_names`]), as `f32`.
    pub(crate) extras: Vec<Vec<f32>>,
    /// Each point's scan, an index into [`CloudStream::viewpoints`] (E57).
    pub(crate) views: Option<Vec<u32>>,
}

/// A cloud file read block by block.
pub(crate) enum CloudStream {
    /// A PLY, ascii or binary.
    Ply(ply::VertexStream),
    /// LAS or LAZ.
    Las(las::LasStream),
    /// A text cloud.
    Text(text::TextStream),
    /// An E57 file's scans.
    E57(e57::E57Stream),
}

impl CloudStream {
    /// The stream of `path`: every cloud format streams.
    ///
    /// # Errors
    /// The reader's errors for the header (PLY, LAS) or the first data lines (text).
    pub(crate) fn open(path: &Path) -> Result<CloudStream> {
        Ok(match kind_of(path)? {
            Kind::Ply => CloudStream::Ply(ply::VertexStream::open(path)?),
            Kind::Las => CloudStream::Las(las::LasStream::open(path)?),
            Kind::Text => CloudStream::Text(text::TextStream::open(path)?),
            Kind::E57 => CloudStream::E57(e57::E57Stream::open(path)?),
        })
    }

    /// The points the header declares (PLY, LAS), or an upper bound (text: its lines), for
    /// progress and reservations; a pass tells the true count.
    pub(crate) fn len_hint(&self) -> usize {
        match self {
            CloudStream::Ply(s) => s.len(),
            CloudStream::Las(s) => s.len(),
            CloudStream::Text(s) => s.len_hint(),
            CloudStream::E57(s) => s.len(),
        }
    }

    /// Whether a second pass costs little next to keeping a copy of the first's positions
    /// (module docs).
    pub(crate) fn rereads_cheaply(&self) -> bool {
        matches!(self, CloudStream::Ply(s) if s.is_binary())
    }

    /// Whether the points have normals.
    pub(crate) fn has_normals(&self) -> bool {
        match self {
            CloudStream::Ply(s) => s.has_normals(),
            CloudStream::Las(_) | CloudStream::E57(_) => false,
            CloudStream::Text(s) => s.has_normals(),
        }
    }

    /// The scanner positions the file gives (E57: one per scan, each block's points
    /// naming theirs in [`VertexBlock::views`]); empty for other formats.
    pub(crate) fn viewpoints(&self) -> Vec<Vec3> {
        match self {
            CloudStream::E57(s) => s.viewpoints(),
            _ => vec![],
        }
    }

    /// The format, as the whole-file reader reports it.
    pub(crate) fn format(&self) -> String {
        match self {
            CloudStream::Ply(s) => s.format(),
            CloudStream::Las(s) => s.format(),
            CloudStream::Text(s) => s.format(),
            CloudStream::E57(s) => s.format(),
        }
    }

    /// The per-point fields the file declares, as [`super::CloudInfo::properties`] lists them.
    pub(crate) fn properties(&self) -> Vec<String> {
        match self {
            CloudStream::Ply(s) => s.properties(),
            CloudStream::Las(s) => s.properties(),
            CloudStream::Text(s) => s.properties(),
            CloudStream::E57(s) => s.properties(),
        }
    }

    /// A PLY file's header text, `ply` through `end_header`; `None` for other formats.
    pub(crate) fn header(&self) -> Option<String> {
        match self {
            CloudStream::Ply(s) => Some(s.header_text()),
            CloudStream::Las(_) | CloudStream::Text(_) | CloudStream::E57(_) => None,
        }
    }

    /// The names of the extra scalar properties, the order of [`VertexBlock::extras`].
    pub(crate) fn extra_names(&self) -> Vec<String> {
        match self {
            CloudStream::Ply(s) => s.extra_names(),
            CloudStream::Las(_) | CloudStream::E57(_) => vec![],
            CloudStream::Text(s) => s.extra_names(),
        }
    }

    /// Call `f(first, block)` on consecutive blocks of points in file order, each decoded and
    /// validated; an empty cloud is an error, never an empty pass.
    ///
    /// # Errors
    /// The stream's first invalid record or point (naming it), its checks of the whole file
    /// (truncation, a count line); `f`'s errors.
    pub(crate) fn for_each_block(
        &self,
        f: impl FnMut(usize, VertexBlock) -> Result<()>,
    ) -> Result<()> {
        match self {
            CloudStream::Ply(s) => s.for_each_block(f),
            CloudStream::Las(s) => s.for_each_block(f),
            CloudStream::Text(s) => s.for_each_block(f),
            CloudStream::E57(s) => s.for_each_block(f),
        }
    }
}

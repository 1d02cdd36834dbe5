//! Running the stages in a run directory: fingerprint → skip if the manifest has a matching,
//! verified entry → run → commit (STYLE §2).

pub mod manifest;

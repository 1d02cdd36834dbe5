//! Stage `sample`.

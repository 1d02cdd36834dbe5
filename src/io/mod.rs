//! Point-cloud input and output.

pub mod atomic;

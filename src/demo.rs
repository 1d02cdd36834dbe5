//! Built-in demo shapes with ground-truth part labels.

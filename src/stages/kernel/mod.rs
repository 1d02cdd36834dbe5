//! Stage `kernel`: the medial kernel (paper §4).

//! Kernel row-block chunk files (format to be specified here).

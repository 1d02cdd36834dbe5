//! Stage `eigen`: block Lanczos over the on-disk kernel.

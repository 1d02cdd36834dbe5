//! End-to-end tests of the `medial-stream` binary: one test binary, one module per area
//! (ripgrep's layout). Each test runs the real binary in its own temporary directory.

#[path = "integration/cli.rs"]
mod cli;
#[path = "integration/compare.rs"]
mod compare;
#[path = "integration/crash.rs"]
mod crash;
#[path = "integration/diffusion.rs"]
mod diffusion;
#[path = "integration/export.rs"]
mod export;
#[path = "integration/hostile.rs"]
mod hostile;
#[path = "integration/memory.rs"]
mod memory;
#[path = "integration/pipeline.rs"]
mod pipeline;
#[path = "integration/reconstruct.rs"]
mod reconstruct;

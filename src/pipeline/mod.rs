//! Running the stages in a run directory.

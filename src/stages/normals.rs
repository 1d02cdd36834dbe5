//! Stage `normals`.

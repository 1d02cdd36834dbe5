//! k-nearest-neighbour queries over point sets (kiddo).

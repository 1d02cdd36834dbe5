//! The `medial-stream` command line.
fn main() {
    println!("medial-stream");
}

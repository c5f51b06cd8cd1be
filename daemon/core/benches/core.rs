//! Criterion benchmarks of the control core (filled in once every module exists).
fn main() {}

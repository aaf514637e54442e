//! `gta-offboard`: the reasoning server.

fn main() {}

//! End-to-end tests of gta: the real binaries over the real transports on 127.0.0.1.
//!
//! This crate may depend on every other crate. Its tests live in `tests/tests/`.

pub mod link_server;
pub mod mirror;
pub mod openai_server;
pub mod workspace;

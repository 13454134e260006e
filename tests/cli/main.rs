//! The one integration-test binary: runs the real tools, each test in its own
//! temp dir. One module per stage.

#[allow(dead_code)]
mod util;

mod docs;
mod dynamics;
mod fem;
mod foundation;
mod golden;
mod hardening;
mod mg;
mod pipeline;
mod pyramid;
mod render;
mod scans;
mod segment;
mod springs;

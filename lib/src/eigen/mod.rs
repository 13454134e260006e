//! Vibration modes: K phi = lambda M phi by ARPACK shift-invert, on the whole
//! body or on a region of it (the paper's local deformation).

pub mod arpack;
pub mod modes;

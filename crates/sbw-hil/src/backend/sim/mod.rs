//! The simulated backends: the plant models of `sbw-model` behind the
//! hardware traits, with a virtual driver on the steering wheel.

pub mod driver;

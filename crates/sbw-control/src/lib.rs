//! Steer-by-wire control (placeholder until the sbw-control issue).
#![no_std]

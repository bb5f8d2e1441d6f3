//! The built-in aerial simulator and benchmark: what lets DreamFly be trained, evaluated and
//! demonstrated on one machine with no download.
//!
//! A seeded procedural [`city`] of buildings and landmarks, a software [`render`]er (RGB,
//! depth, instance ids), OpenFly's [`dynamics`] with a swept collision check, a hybrid-A*
//! [`expert`], an [`instructions`] generator, OpenFly's [`metrics`], and OpenFly-format
//! [`dataset`]s with the benchmark's [`splits`]; [`progress`] bars for the long jobs over them.

pub mod city;
pub mod dataset;
pub mod dynamics;
pub mod expert;
pub mod geometry;
pub mod grid;
pub mod human;
pub mod instruction_reading;
pub mod instructions;
pub mod language;
pub mod legs;
pub mod map;
pub mod metrics;
pub mod palette;
pub mod progress;
pub mod render;
pub mod route;
pub mod splits;

//! DreamFly edge: the per-drone process (vehicle backends, the control loop, hover fallback).
//!
//! Empty until the edge–cloud issue lands; it exists now so the workspace has its final
//! shape and the layering (edge → proto, sim; never edge ↔ cloud) is fixed from the start.

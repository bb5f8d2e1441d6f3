//! The one size switch every training stage shares.

use clap::ValueEnum;

/// The model sizes and optimiser defaults a stage starts from; a recipe's settings go on top.
#[derive(Clone, Copy, ValueEnum)]
pub enum Preset {
    /// The shipped sizes and settings (the shipped checkpoints' whole recipes are in
    /// config/recipes/).
    Default,
    /// Seconds; for tests.
    Tiny,
}

//! DreamFly lab: what trains and measures the method, kept apart from what serves it.
//!
//! [`train`] holds every training stage (the router, the reader, the policy with L_act,
//! LiteStop) and the data they read; [`sets`] loads dataset splits and their cached decision
//! steps; [`flying`] flies methods closed-loop through the edge loop with the plan service
//! in-process; [`dagger`] and [`corrected`] make and hold corrected training data; [`fit`]
//! scores teacher-forced fits; [`seq2seq`] and [`text_follower`] are the baselines the product
//! does not serve; [`plots`] draws curves and charts; [`recipe`] describes a shipped
//! checkpoint's whole training as a file; [`cli`] is `dreamfly lab`.
//!
//! The lab depends on `dreamfly-cloud`, `dreamfly-edge` and `dreamfly-sim`; nothing in the
//! product depends on it.

pub mod cli;
pub mod corrected;
pub mod dagger;
pub mod fit;
pub mod flying;
pub mod plots;
pub mod recipe;
pub mod seq2seq;
pub mod sets;
pub mod text_follower;
pub mod train;

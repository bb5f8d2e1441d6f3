//! The Seq2Seq baseline of the paper's Table 1: a small recurrent policy (AerialVLN / OpenFly's
//! Seq2Seq, adapted to a stateless plan service), trained on the same cached decision steps
//! as DreamFly and served behind the same [`DecisionPolicy`](dreamfly_cloud::serve::service::DecisionPolicy)
//! seam. [`model`] is the network, [`train`] its cross-entropy training and checkpoints,
//! [`planner`] what `dreamfly lab eval` flies.

pub mod model;
pub mod planner;
pub mod train;

pub use model::{Seq2Seq, Seq2SeqConfig};
pub use planner::Seq2SeqPlanner;

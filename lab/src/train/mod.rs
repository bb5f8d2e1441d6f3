//! Every training stage of the shipped models.
//!
//! [`router`] trains the memory's dual-encoder router on simulator renders; [`reader`]
//! pretrains the policy's text path on whole expert routes ([`routes`]); [`policy`] trains the policy with
//! L_act ([`loss`]) on cached prefix memories ([`data`], built by [`prefix`]) and LiteStop on
//! the frozen policy; [`init`] draws fresh weights from the run's seed; [`text`] reads the
//! instructions (vocabulary or the frozen text encoder, its outputs computed once).

pub mod data;
pub mod init;
pub mod loss;
pub mod policy;
pub mod prefix;
pub mod reader;
pub mod router;
pub mod routes;
pub mod text;

//! Making what PRC learns from: D4RL-style datasets from behaviour runs (`generate`) and step 1, the
//! reward model and the clones (`pretrain`).

pub mod generate;
pub mod import_prefs;
pub mod io;
pub mod prefs;
pub mod pretrain;

//! A request, from another thread, that a long run end early: the Python module's Ctrl-C,
//! which it cannot deliver while a run holds no interpreter lock. [`Stop`] is cheap to clone
//! and to check; `augment` and `eval` check theirs between batches and then end with
//! [`Error::Stopped`], writing nothing, as after any other error. The command line needs none:
//! a signal ends its process, and the process's signal handler its partial output.
//!
//! ```
//! use ctdg_infer::stop::Stop;
//!
//! let stop = Stop::default();
//! let theirs = stop.clone();
//! std::thread::spawn(move || theirs.request()).join().unwrap();
//! assert!(stop.check().is_err());
//! ```
use std::sync::{
    atomic::{AtomicBool, Ordering},
    Arc,
};

use crate::error::{Error, Result};

/// Shared by the run and whoever may stop it; never requested unless [`Stop::request`] is called.
#[derive(Debug, Clone, Default)]
pub struct Stop(Arc<AtomicBool>);

impl Stop {
    pub fn request(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// [`Error::Stopped`] once requested.
    pub fn check(&self) -> Result<()> {
        if self.0.load(Ordering::Relaxed) {
            Err(Error::Stopped)
        } else {
            Ok(())
        }
    }
}

//! The one place a process reads an iceoryx2 topic: [`Input::take`] gives the oldest queued
//! sample and [`Input::drain`] hands every queued one to a closure, by value and in arrival
//! order, each returned to the publisher before it is handled (so a slow handler never holds
//! the publisher's memory).

use std::fmt::Debug;

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::ZeroCopySend;

use super::Ipc;
use crate::error::Error;

/// A topic's subscriber, read only through [`Input::take`], [`Input::drain`] and
/// [`Input::try_drain`].
pub struct Input<T: Debug + ZeroCopySend + Copy + 'static> {
    sub: Subscriber<Ipc, T, ()>,
    /// What a receive error is reported as (`receive <what>: ...`).
    what: &'static str,
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Input<T> {
    /// Reads `sub`; `what` names it in errors.
    pub fn new(sub: Subscriber<Ipc, T, ()>, what: &'static str) -> Self {
        Self { sub, what }
    }

    /// The oldest queued sample by value, or `None`. Allocates nothing unless iceoryx2 fails.
    #[inline]
    pub fn take(&self) -> Result<Option<T>, Error> {
        let sample = self.sub.receive().map_err(Error::failed(self.what))?;
        Ok(sample.map(|s| *s.payload()))
    }

    /// Hands every queued sample to `each`, stopping at the first error it returns; the number
    /// handed.
    #[inline]
    pub fn try_drain<E: From<Error>>(
        &self,
        mut each: impl FnMut(T) -> Result<(), E>,
    ) -> Result<usize, E> {
        let mut handed = 0;
        while let Some(msg) = self.take()? {
            each(msg)?;
            handed += 1;
        }
        Ok(handed)
    }

    /// [`Input::try_drain`] with a handler that cannot fail.
    #[inline]
    pub fn drain(&self, mut each: impl FnMut(T)) -> Result<usize, Error> {
        self.try_drain(|msg| {
            each(msg);
            Ok::<(), Error>(())
        })
    }

    /// Whether a sample is queued (what the polling wait strategies ask).
    #[inline]
    pub fn has_samples(&self) -> bool {
        self.sub.has_samples().unwrap_or(false)
    }
}

//! The one place anything in the tree reads an iceoryx2 topic (the processes, the tests, the
//! benches, the C ABI): [`Input::take`] gives the oldest queued sample and [`Input::drain`]
//! hands every queued one to a closure, by value and in arrival order, each returned to the
//! publisher before it is handled (so a slow handler never holds the publisher's memory).
//! [`Input::take_sample`] is the one way to look at a sample in place, for the readers that
//! must not copy it out (the allocation tests, the raw-hop benchmark).

use std::fmt::Debug;

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::ZeroCopySend;
use iceoryx2::sample::Sample;
use iceoryx2::service::Service;

use super::Ipc;
use obsloop_core::error::Error;

/// A topic's subscriber, read only through [`Input::take`], [`Input::drain`],
/// [`Input::try_drain`] and [`Input::take_sample`]. `S` is obsloop's [`Ipc`] everywhere but in
/// the test that compares it with iceoryx2's own `ipc::Service` (`tests/pool_rc_alloc.rs`).
pub struct Input<T: Debug + ZeroCopySend + Copy + 'static, S: Service = Ipc> {
    sub: Subscriber<S, T, ()>,
    /// What a receive error is reported as (`receive <what>: ...`).
    what: &'static str,
}

impl<T: Debug + ZeroCopySend + Copy + 'static, S: Service> Input<T, S> {
    /// Reads `sub`; `what` names it in errors.
    pub fn new(sub: Subscriber<S, T, ()>, what: &'static str) -> Self {
        Self { sub, what }
    }

    /// The oldest queued sample by value, or `None`. Allocates nothing unless iceoryx2 fails.
    #[inline]
    pub fn take(&self) -> Result<Option<T>, Error> {
        Ok(self.take_sample()?.map(|s| *s.payload()))
    }

    /// The oldest queued sample itself, or `None`: iceoryx2's zero-copy view of the payload in
    /// the publisher's shared memory (it derefs to `T`), held from the publisher until it is
    /// dropped. For a reader that must look without copying the payload out: the allocation
    /// tests' receive cycle and the benchmark's raw hop. A stage uses [`Input::take`] or
    /// [`Input::drain`], which never hold a sample. Allocates nothing unless iceoryx2 fails.
    #[inline]
    pub fn take_sample(&self) -> Result<Option<Sample<S, T, ()>>, Error> {
        self.sub.receive().map_err(Error::failed(self.what))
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

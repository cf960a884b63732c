//! The sensor stage: `y_k = h(x_k) + v_k` on every plant state, the applied control forwarded.

use nalgebra::{DefaultAllocator, Dim, OVector, U1};

use obsloop_core::dims::Alloc;
use obsloop_core::sensor::{Reading, Sensor};
use obsloop_core::stage::Stage;

use crate::observe::report::{Detail, SensorReport};
use crate::pipeline::runner::{At, Emit, Task};
use crate::wire::msg::{FLAG_INVALID, MeasurementMsg, StateMsg};
use crate::wire::stage_topics::Process;

/// The sensor as a task of the runner: one reading `y = h(x) + v` per state.
pub struct SensorTask<N: Dim, M: Dim>
where
    DefaultAllocator: Alloc<N, U1, M>,
{
    /// The sensor.
    pub sensor: Sensor<N, M>,
    reading: Reading<M>,
    /// The state as received (allocated once).
    x: OVector<f64, N>,
}

impl<N: Dim, M: Dim> SensorTask<N, M>
where
    DefaultAllocator: Alloc<N, U1, M>,
{
    /// The task for `n` states; every buffer is allocated here.
    pub fn new(sensor: Sensor<N, M>, n: N) -> Self {
        Self {
            reading: Reading::zeros(sensor.noise_std().shape_generic().0),
            x: OVector::zeros_generic(n, U1),
            sensor,
        }
    }
}

impl<N: Dim, M: Dim> Task for SensorTask<N, M>
where
    DefaultAllocator: Alloc<N, U1, M>,
{
    type Input = StateMsg;
    type Output = MeasurementMsg;
    const PROCESS: Process = Process::Sensor;

    /// A finite state of the run's size and a finite applied control (its length is the
    /// EKF's to check).
    #[inline]
    fn valid(&self, m: &StateMsg) -> bool {
        m.x.finite_of_len(self.x.len()) && m.u_applied.as_slice().iter().all(|v| v.is_finite())
    }

    /// `FLAG_INVALID` when unmeasurable, or when the state is not `N` long.
    #[inline]
    fn process(&mut self, m: &StateMsg, _at: &At, out: &mut MeasurementMsg) -> Emit {
        out.u_applied = m.u_applied;
        match m.x.get_into(&mut self.x) {
            true => {
                self.sensor.step(&self.x, &mut self.reading);
                out.y.set(&self.reading.y);
                if !self.reading.valid {
                    out.h.flags |= FLAG_INVALID;
                }
            }
            false => out.h.flags |= FLAG_INVALID,
        }
        Emit::Publish
    }

    fn report(&self) -> Detail {
        Detail::Sensor(SensorReport {
            invalid_readings: self.sensor.invalid_count(),
        })
    }
}

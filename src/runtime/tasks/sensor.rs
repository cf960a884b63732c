//! The sensor stage: `y_k = h(x_k) + v_k` on every plant state, the applied control forwarded.

use crate::sensor::{Reading, Sensor};
use crate::stage::Stage;

use super::super::Process;
use super::super::msg::{FLAG_INVALID, MeasurementMsg, StateMsg};
use super::super::report::{Detail, SensorReport};
use super::super::runner::{At, Emit, Task};

pub struct SensorTask<const N: usize, const M: usize> {
    pub sensor: Sensor<N, M>,
    reading: Reading<M>,
}

impl<const N: usize, const M: usize> SensorTask<N, M> {
    pub fn new(sensor: Sensor<N, M>) -> Self {
        Self {
            sensor,
            reading: Reading::default(),
        }
    }
}

impl<const N: usize, const M: usize> Task for SensorTask<N, M> {
    type Input = StateMsg;
    type Output = MeasurementMsg;
    const PROCESS: Process = Process::Sensor;

    /// `FLAG_INVALID` when unmeasurable, or when the state is not `N` long.
    #[inline]
    fn process(&mut self, m: &StateMsg, _at: &At, out: &mut MeasurementMsg) -> Emit {
        out.u_applied = m.u_applied;
        match m.x.get::<N>() {
            Some(x) => {
                self.sensor.step(&x, &mut self.reading);
                out.y.set(&self.reading.y);
                if !self.reading.valid {
                    out.h.flags |= FLAG_INVALID;
                }
            }
            None => out.h.flags |= FLAG_INVALID,
        }
        Emit::Publish
    }

    fn report(&self) -> Detail {
        Detail::Sensor(SensorReport {
            invalid_readings: self.sensor.invalid_count(),
        })
    }
}

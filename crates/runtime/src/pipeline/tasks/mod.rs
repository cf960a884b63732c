//! The loop's stages as the runner drives them: each holds the library stage and converts
//! between messages and the stage's input and output.

pub mod controller;
pub mod ekf;
pub mod plant;
pub mod sensor;

pub use controller::ControllerTask;
pub use ekf::EkfTask;
pub use plant::PlantTask;
pub use sensor::SensorTask;

use nalgebra::{DefaultAllocator, Dim};
use obsloop_core::dims::{Alloc, InputDim};
use obsloop_core::scenario::SizedScenario;
use obsloop_core::sim::Stages;

use crate::settings::Settings;

/// The run's four stages, built by the same constructor as `obsloop simulate`, at the loop's
/// period.
pub fn stages<N: Dim, NU: InputDim, M: Dim>(
    s: &Settings,
    f: &SizedScenario<N, NU, M>,
) -> Stages<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    stages_at(f, s.seed, s.period_ns)
}

/// The run's stages from what a recording keeps (seed, period): `obsloop replay` rebuilds the
/// EKF and controller with this, the very constructor the processes used.
pub fn stages_at<N: Dim, NU: InputDim, M: Dim>(
    f: &SizedScenario<N, NU, M>,
    seed: u64,
    period_ns: u64,
) -> Stages<N, NU, M>
where
    DefaultAllocator: Alloc<N, NU, M>,
{
    Stages::at_period(
        f,
        f.gains.clone(),
        f.x0.clone(),
        seed,
        period_ns as f64 * 1e-9,
    )
}

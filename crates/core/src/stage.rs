//! One step function per loop stage. Each stage is pure computation on its input and output, so
//! the same code runs in-process (simulation, reproduction, tests) and as an iceoryx2 process.

/// A loop stage (plant, sensor, EKF, controller).
pub trait Stage {
    /// What the stage reads each tick.
    type Input;
    /// What the stage writes each tick.
    type Output;
    /// Advances the stage by one tick. Implementations must not allocate or perform I/O.
    fn step(&mut self, input: &Self::Input, output: &mut Self::Output);
}

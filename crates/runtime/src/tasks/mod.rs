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

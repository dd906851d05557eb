//! robot_adapter: the robot side of vservo. [`driver`] defines the driver lifecycle and the
//! robot's own command checks; [`sim`] is a simulated robot; `hses` talks to a Yaskawa
//! controller over UDP, `ur` a Universal Robots controller over RTDE. [`config`] is `robot.toml`, [`executor`] the robot daemon's command
//! execution without IPC (`vs-robot` is its wiring).

pub mod audit;
pub mod config;
pub mod driver;
pub mod envelope;
pub mod executor;
pub mod hses;
pub mod jog;
pub mod latch;
pub mod reset;
pub mod sim;
pub mod ur;
pub mod watch;

//! robot_adapter: the robot side of vservo. [`driver`] defines the driver lifecycle and the
//! robot's own command checks; [`sim`] is a simulated robot; `hses` talks to a Yaskawa
//! controller over UDP.

pub mod audit;
pub mod driver;
pub mod hses;
pub mod jog;
pub mod sim;
pub mod watch;

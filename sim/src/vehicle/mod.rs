//! Vehicles: the simulated drone (a `MuJoCo` quadrotor behind an emulated flight controller)
//! and the rover (a differential drive, driven by the emulated Nav2 in [`crate::ros2`]).

pub mod drone;
pub mod fc;
pub mod pwm;
pub mod rover;

/// Splices a vehicle's `<body>` (before the last `</worldbody>`) and its `<actuator>` section
/// (before `</mujoco>`) into a scene's MJCF; on failure, the element that is missing.
fn splice_into_mjcf(mjcf: &str, body: &str, actuators: &str) -> Result<String, &'static str> {
    let wb = mjcf.rfind("</worldbody>").ok_or("</worldbody>")?;
    let end = mjcf.rfind("</mujoco>").ok_or("</mujoco>")?;
    if end < wb {
        return Err("</mujoco>");
    }
    let mut out = String::with_capacity(mjcf.len() + body.len() + actuators.len());
    out.push_str(&mjcf[..wb]);
    out.push_str(body);
    out.push_str(&mjcf[wb..end]);
    out.push_str(actuators);
    out.push_str(&mjcf[end..]);
    Ok(out)
}

//! `MuJoCo` through mujoco-rs: load an MJCF world and step it.
//!
//! The library is `MuJoCo` 3.17.0 from the `PyPI` wheel, fetched by the build (see
//! `sim/scripts/mujoco-pkg-config` and DESIGN §7). This module is the only place that talks to
//! mujoco-rs; vehicles, cameras and the clock build on [`Physics`].

use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase};

/// The `MuJoCo` version this crate is built against (mujoco-rs `=7.0.0`).
pub const MUJOCO_VERSION: &str = "3.17.0";

/// Errors from loading or querying a `MuJoCo` world.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// `MuJoCo` rejected the MJCF (the message is `MuJoCo`'s own).
    #[error("MuJoCo could not load the MJCF: {0}")]
    Load(String),
}

/// A loaded `MuJoCo` model and its simulation state.
pub struct Physics {
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
}

impl std::fmt::Debug for Physics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Physics")
            .field("ngeom", &self.model.ngeom())
            .field("nbody", &self.model.nbody())
            .field("time_s", &self.data.time())
            .finish_non_exhaustive()
    }
}

impl Physics {
    /// Loads a model from an MJCF string and makes its simulation state.
    ///
    /// # Panics
    /// mujoco-rs panics if the linked `libmujoco` is not the version it binds (3.17.0); the
    /// build fetches exactly that version, so this only happens with a foreign
    /// `MUJOCO_DYNAMIC_LINK_DIR`.
    pub fn from_mjcf(mjcf: &str) -> Result<Self, Error> {
        let model = MjModel::from_xml_string(mjcf).map_err(|err| Error::Load(format!("{err}")))?;
        let model = Arc::new(model);
        let data = MjData::new(Arc::clone(&model));
        Ok(Self { model, data })
    }

    /// Advances the simulation by one physics step of the model's timestep.
    pub fn step(&mut self) {
        self.data.step();
    }

    /// The simulation time in seconds.
    pub fn time_s(&self) -> f64 {
        self.data.time()
    }

    /// The model's physics timestep in seconds.
    pub fn timestep_s(&self) -> f64 {
        self.model.opt().timestep
    }

    /// The number of geoms in the model.
    pub fn geom_count(&self) -> usize {
        self.model.ngeom() as usize
    }

    /// The number of bodies in the model, the world body included.
    pub fn body_count(&self) -> usize {
        self.model.nbody() as usize
    }

    /// The number of lights in the model.
    pub fn light_count(&self) -> usize {
        self.model.nlight() as usize
    }

    /// The number of contacts found in the last step.
    pub fn contact_count(&self) -> usize {
        usize::try_from(self.data.ncon()).unwrap_or(0)
    }

    /// The id of the geom with this name, if there is one.
    pub fn geom_id(&self, name: &str) -> Option<usize> {
        self.model.name_to_id(MjtObjBase::mjOBJ_GEOM, name)
    }

    /// The name of the geom with this id, if it has one.
    pub fn geom_name(&self, id: usize) -> Option<&str> {
        self.model.id_to_name(MjtObjBase::mjOBJ_GEOM, id)
    }

    /// The world position of the body with this name (as of the last step), if there is one.
    pub fn body_position(&self, name: &str) -> Option<[f64; 3]> {
        let id = self.model.name_to_id(MjtObjBase::mjOBJ_BODY, name)?;
        self.data.xpos().get(id).copied()
    }

    /// The model, for the parts of the simulator that need more than this wrapper offers.
    pub fn model(&self) -> &MjModel {
        &self.model
    }

    /// The simulation state, for the parts of the simulator that need more than this wrapper
    /// offers (cameras read it to render and ray-cast).
    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    /// The simulation state, mutably: `MuJoCo`'s scene update and ray casts take it mutably.
    pub fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BALL: &str = r#"<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1"/>
    <body name="ball" pos="0 0 1"><freejoint/><geom name="ball" type="sphere" size="0.1"/></body>
  </worldbody>
</mujoco>"#;

    #[test]
    fn a_ball_falls_and_lands_on_the_floor() {
        let mut physics = Physics::from_mjcf(BALL).unwrap();
        assert_eq!(physics.geom_count(), 2);
        assert_eq!(physics.geom_id("ball"), Some(1));
        assert_eq!(physics.geom_name(0), Some("floor"));
        for _ in 0..1000 {
            physics.step();
        }
        assert!((physics.time_s() - 1000.0 * physics.timestep_s()).abs() < 1e-9);
        assert!(physics.contact_count() >= 1);
        let [x, y, z] = physics.body_position("ball").unwrap();
        assert!(
            x.abs() < 1e-6 && y.abs() < 1e-6 && (z - 0.1).abs() < 0.01,
            "{z}"
        );
        assert!(physics.body_position("nothing").is_none());
    }

    #[test]
    fn bad_mjcf_is_an_error_with_mujocos_message() {
        let err =
            Physics::from_mjcf("<mujoco><worldbody><geom type=\"nonsense\"/></worldbody></mujoco>")
                .unwrap_err();
        assert!(err.to_string().contains("MuJoCo could not load"), "{err}");
    }
}

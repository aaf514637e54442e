//! What the model sees: the bird's-eye view of the map ([`bev`]) and colour renders of the map
//! from hypothetical poses ([`imagined`]).

pub mod bev;
pub mod imagined;
pub mod skip;

pub use bev::{BevConfig, BevOverlay, BevRender, BevTransform, Pose2, render_bev};
pub use imagined::{
    ImaginedConfig, ImaginedView, PinholeCamera, camera_looking_along, render_imagined,
};

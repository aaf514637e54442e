//! TSDF integration.

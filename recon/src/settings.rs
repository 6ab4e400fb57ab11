//! Range checks of the reconstruction settings, so a bad value in a settings file or a flag is
//! an error naming the setting (`[tsdf] voxel = 0: must be > 0`), never an `assert!` or a
//! division by zero deep in the pipeline.

use crate::align::AlignOptions;
use crate::fusion::FusionOptions;
use crate::loops::LoopOptions;
use crate::tsdf::TsdfOptions;

/// A setting outside its range: `[table] key = value: what it must be`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("[{table}] {key} = {value}: {must}")]
pub struct SettingError {
    /// The settings table (`align`, `fusion`, ...).
    pub table: &'static str,
    /// The key inside it.
    pub key: &'static str,
    /// The value given.
    pub value: String,
    /// What the value must be.
    pub must: &'static str,
}

/// Checks one value: `ok` or a [`SettingError`].
fn check(table: &'static str, key: &'static str, value: impl std::fmt::Display, ok: bool, must: &'static str) -> Result<(), SettingError> {
    if ok { Ok(()) } else { Err(SettingError { table, key, value: value.to_string(), must }) }
}

fn positive(x: f64) -> bool {
    x > 0.0 && x.is_finite()
}

fn non_negative(x: f64) -> bool {
    x >= 0.0 && x.is_finite()
}

fn fraction(x: f64) -> bool {
    (0.0..=1.0).contains(&x)
}

impl AlignOptions {
    /// Range checks (see the module).
    pub fn validate(&self) -> Result<(), SettingError> {
        let t = "align";
        check(t, "huber_relative", self.huber_relative, positive(self.huber_relative), "must be > 0")?;
        check(t, "max_iterations", self.max_iterations, self.max_iterations >= 1, "must be >= 1")?;
        check(t, "tolerance", self.tolerance, non_negative(self.tolerance), "must be >= 0")?;
        check(t, "gate_percentile", self.gate_percentile, (0.0..100.0).contains(&self.gate_percentile), "must be in [0, 100)")?;
        check(t, "max_correspondences", self.max_correspondences, self.max_correspondences >= 3, "must be >= 3")?;
        check(t, "min_correspondences", self.min_correspondences, self.min_correspondences <= self.max_correspondences, "must be <= max_correspondences")?;
        check(t, "max_median_residual", self.max_median_residual, positive(self.max_median_residual), "must be > 0")?;
        check(t, "min_inlier_ratio", self.min_inlier_ratio, fraction(self.min_inlier_ratio), "must be in [0, 1]")?;
        check(t, "max_scale_jump", self.max_scale_jump, self.max_scale_jump >= 1.0 && self.max_scale_jump.is_finite(), "must be >= 1")
    }
}

impl LoopOptions {
    /// Range checks (see the module).
    pub fn validate(&self) -> Result<(), SettingError> {
        let t = "loops";
        check(t, "radius_relative", self.radius_relative, positive(self.radius_relative), "must be > 0")?;
        check(t, "max_view_angle_deg", self.max_view_angle_deg, positive(self.max_view_angle_deg) && self.max_view_angle_deg <= 180.0, "must be in (0, 180]")?;
        check(t, "icp_iterations", self.icp_iterations, self.icp_iterations >= 1, "must be >= 1")?;
        check(t, "min_inlier_ratio", self.min_inlier_ratio, fraction(self.min_inlier_ratio), "must be in [0, 1]")?;
        check(t, "max_median_residual", self.max_median_residual, positive(self.max_median_residual), "must be > 0")?;
        check(t, "loop_weight", self.loop_weight, positive(self.loop_weight), "must be > 0")?;
        check(t, "huber", self.huber, positive(self.huber), "must be > 0")?;
        check(t, "max_iterations", self.max_iterations, self.max_iterations >= 1, "must be >= 1")?;
        check(t, "max_chunks", self.max_chunks, (2..=10_000).contains(&self.max_chunks), "must be in [2, 10000] (the normal equations are dense)")
    }
}

impl FusionOptions {
    /// Range checks (see the module).
    pub fn validate(&self) -> Result<(), SettingError> {
        let t = "fusion";
        check(t, "conf_percentile", self.conf_percentile, (0.0..100.0).contains(&self.conf_percentile), "must be in [0, 100)")?;
        check(t, "min_confidence", self.min_confidence, self.min_confidence.is_finite(), "must be a number")?;
        if let Some([lo, hi]) = self.depth_range {
            check(t, "depth_range", format!("[{lo}, {hi}]"), lo >= 0.0 && hi > lo && hi.is_finite(), "must be [min, max] with 0 <= min < max")?;
        }
        if let Some(v) = self.voxel {
            check(t, "voxel", v, non_negative(v), "must be >= 0 (0 = no downsampling)")?;
        }
        if let Some(c) = &self.consistency {
            let t = "fusion.consistency";
            check(t, "neighbours", c.neighbours, (1..=1000).contains(&c.neighbours), "must be in [1, 1000]")?;
            check(t, "max_reprojection_px", c.max_reprojection_px, positive(c.max_reprojection_px), "must be > 0")?;
            check(t, "max_relative_depth", c.max_relative_depth, positive(c.max_relative_depth), "must be > 0")?;
            check(t, "min_views", c.min_views, c.min_views <= c.neighbours, "must be <= neighbours")?;
        }
        if let Some(o) = &self.outliers {
            let t = "fusion.outliers";
            check(t, "neighbours", o.neighbours, (2..=1000).contains(&o.neighbours), "must be in [2, 1000]")?;
            check(t, "std_ratio", o.std_ratio, positive(o.std_ratio), "must be > 0")?;
        }
        Ok(())
    }
}

impl TsdfOptions {
    /// Range checks (see the module).
    pub fn validate(&self) -> Result<(), SettingError> {
        let t = "tsdf";
        if let Some(v) = self.voxel {
            check(t, "voxel", v, positive(v), "must be > 0")?;
        }
        check(t, "trunc_voxels", self.trunc_voxels, positive(self.trunc_voxels) && self.trunc_voxels <= 100.0, "must be in (0, 100]")?;
        check(t, "min_observations", self.min_observations, (self.min_observations as f64) >= 0.0 && self.min_observations.is_finite(), "must be >= 0")?;
        if let Some(d) = self.depth_max {
            check(t, "depth_max", d, d > 0.0 && d.is_finite(), "must be > 0")?;
        }
        check(t, "allocation_stride", self.allocation_stride, (1..=1024).contains(&self.allocation_stride), "must be in [1, 1024]")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_pass_and_bad_values_name_their_setting() {
        AlignOptions::default().validate().unwrap();
        LoopOptions::default().validate().unwrap();
        FusionOptions::default().validate().unwrap();
        FusionOptions::ground_truth().validate().unwrap();
        TsdfOptions::default().validate().unwrap();
        let e = TsdfOptions { voxel: Some(0.0), ..Default::default() }.validate().unwrap_err();
        assert_eq!(e.to_string(), "[tsdf] voxel = 0: must be > 0");
        let e = AlignOptions { max_correspondences: 0, ..Default::default() }.validate().unwrap_err();
        assert_eq!((e.table, e.key), ("align", "max_correspondences"));
        let e = FusionOptions { conf_percentile: f64::NAN, ..Default::default() }.validate().unwrap_err();
        assert_eq!(e.key, "conf_percentile");
        let e = LoopOptions { max_chunks: 0, ..Default::default() }.validate().unwrap_err();
        assert_eq!(e.key, "max_chunks");
    }
}

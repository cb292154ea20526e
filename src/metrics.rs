//! Image error metrics for comparing renders with a reference (a converged path-traced image).
//!
//! The headline number is the relative L2 error over linear RGB, `‖c − r‖ / ‖r‖` with every channel of
//! every selected pixel pooled. Over all pixels it is dominated by the light's own (very bright)
//! pixels and their edges, so it is also reported over the pixels that do not see a light directly.

use crate::render::LinearImage;
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum MetricError {
    #[error("image sizes differ: {0}×{1} vs {2}×{3}")]
    Size(usize, usize, usize, usize),
    #[error("the selection is empty or the reference is black there")]
    Empty,
}

/// `‖c − r‖ / ‖r‖` over linear RGB of the pixels where `select` holds (all when `None`).
pub fn relative_l2(
    candidate: &LinearImage,
    reference: &LinearImage,
    select: Option<&[bool]>,
) -> Result<f64, MetricError> {
    if (candidate.width, candidate.height) != (reference.width, reference.height) {
        return Err(MetricError::Size(candidate.width, candidate.height, reference.width, reference.height));
    }
    let mut num = 0.0f64;
    let mut den = 0.0f64;
    for (i, (c, r)) in candidate.pixels.iter().zip(&reference.pixels).enumerate() {
        if select.is_some_and(|s| !s[i]) {
            continue;
        }
        for k in 0..3 {
            let d = f64::from(c[k]) - f64::from(r[k]);
            num += d * d;
            den += f64::from(r[k]) * f64::from(r[k]);
        }
    }
    if den > 0.0 {
        Ok((num / den).sqrt())
    } else {
        Err(MetricError::Empty)
    }
}

/// Pixels that see no emitter directly, from a mask image that is non-zero exactly where one is seen
/// (a render with every reflectance set to 0).
pub fn unlit_pixels(mask: &LinearImage) -> Vec<bool> {
    mask.pixels.iter().map(|p| p[0] <= 0.0 && p[1] <= 0.0 && p[2] <= 0.0).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_l2_basics() {
        let r = LinearImage { width: 2, height: 1, pixels: vec![[1.0, 1.0, 1.0, 1.0], [3.0, 0.0, 4.0, 1.0]] };
        let mut c = r.clone();
        assert_eq!(relative_l2(&c, &r, None), Ok(0.0));
        c.pixels[1][2] = 5.0;
        let e = relative_l2(&c, &r, None).unwrap();
        assert!((e - (1.0f64 / 28.0).sqrt()).abs() < 1e-12);
        assert_eq!(relative_l2(&c, &r, Some(&[true, false])), Ok(0.0));
        let small = LinearImage { width: 1, height: 1, pixels: vec![[0.0; 4]] };
        assert!(matches!(relative_l2(&small, &r, None), Err(MetricError::Size(..))));
        assert_eq!(unlit_pixels(&r), vec![false, false]);
    }
}

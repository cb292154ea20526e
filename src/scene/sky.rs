//! The sky: light arriving from infinity, from every direction the scene does not block.
//!
//! A sky is a radiance distribution over the sphere of directions, `L(ω) = L₀ g(ω)`: a scale `L₀`
//! (RGB, W·m⁻²·sr⁻¹) times a dimensionless shape `g` about the zenith, glTF's up axis `+Y`
//! ([`ZENITH`]):
//!
//! * [`Sky::Uniform`] — `g = 1` over the whole sphere. An unoccluded surface of any orientation
//!   receives `H = ∫ L max(0, n·ω) dω = π L₀`, so a grey plate of reflectance ρ shows `B = ρπL₀`.
//! * [`Sky::Overcast`] — the CIE standard overcast sky (Moon & Spencer 1942): `g = (1 + 2 cos θ)/3`
//!   for zenith angles `θ ≤ 90°`, `L₀` the zenith radiance, and nothing below the horizon (the
//!   formula is an upper-hemisphere model). A horizontal surface receives `(7/9) π L₀`.
//!
//! [`Sky::open_irradiance`] gives what a surface of normal `n` receives from the whole sky, in
//! closed form: the solver scales it by the weighted fraction of the sky each element sees
//! ([`crate::formfactor::sky`]), so an unoccluded surface gets it exactly.
//!
//! Written as a setting (`--sky`, the API's `sky`): `L` or `R,G,B` for a uniform sky,
//! `overcast:L` or `overcast:R,G,B` for the overcast one.

use crate::color::{Irradiance, Radiance, Rgb};
use glam::DVec3;
use std::f64::consts::PI;

/// The zenith: glTF's up axis.
pub const ZENITH: DVec3 = DVec3::Y;

/// Largest sky radiance accepted per channel, W·m⁻²·sr⁻¹. A clear daylight sky is of the order of
/// 10⁴ (in the photometric-as-radiometric convention of glTF's nits); far beyond that, values
/// only invite overflow in the power sums.
pub const MAX_SKY_RADIANCE: f64 = 1e9;

/// A sky (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sky {
    /// Radiance `L₀` from every direction.
    Uniform(Radiance),
    /// CIE overcast sky of zenith radiance `L₀`.
    Overcast(Radiance),
}

impl Sky {
    /// The scale `L₀`: the uniform radiance, or the zenith radiance.
    pub fn scale(&self) -> Radiance {
        match *self {
            Sky::Uniform(l) | Sky::Overcast(l) => l,
        }
    }

    /// The shape `g(ω)` for a unit direction `dir` pointing towards the sky.
    pub fn shape(&self, dir: DVec3) -> f64 {
        match self {
            Sky::Uniform(_) => 1.0,
            Sky::Overcast(_) => {
                let c = dir.dot(ZENITH);
                if c > 0.0 {
                    (1.0 + 2.0 * c) / 3.0
                } else {
                    0.0
                }
            }
        }
    }

    /// The radiance arriving from direction `dir` (unit, towards the sky).
    pub fn radiance_from(&self, dir: DVec3) -> Radiance {
        self.scale() * self.shape(dir)
    }

    /// `∫ g(ω) max(0, n·ω) dω` over the whole sky, sr: what a surface of unit normal `n` that sees
    /// all of it receives, per unit of [`Sky::scale`].
    ///
    /// Uniform: π for every `n`. Overcast, with `α` the angle between `n` and the zenith: the two
    /// integrals over the lune where `n·ω > 0` and `ω` is above the horizon,
    /// `∫ n·ω dω = π (1 + cos α)/2` and `∫ (n·ω)(z·ω) dω = (2/3)((π − α) cos α + sin α)`, give
    /// `(1/3)[π (1 + cos α)/2 + (4/3)((π − α) cos α + sin α)]`: `7π/9` facing up, 0 facing down
    /// (the unit tests check both integrals by quadrature).
    pub fn open_factor(&self, n: DVec3) -> f64 {
        match self {
            Sky::Uniform(_) => PI,
            Sky::Overcast(_) => {
                let cos = n.dot(ZENITH).clamp(-1.0, 1.0);
                let (alpha, sin) = (cos.acos(), (1.0 - cos * cos).max(0.0).sqrt());
                let lune = PI * (1.0 + cos) / 2.0;
                let lune_cos = 2.0 / 3.0 * ((PI - alpha) * cos + sin);
                ((lune + 2.0 * lune_cos) / 3.0).max(0.0)
            }
        }
    }

    /// The irradiance a surface of unit normal `n` receives from the whole, unoccluded sky, W/m².
    pub fn open_irradiance(&self, n: DVec3) -> Irradiance {
        Irradiance(self.scale().0 * self.open_factor(n))
    }

    /// Checks the scale: finite, non-negative and at most [`MAX_SKY_RADIANCE`] per channel.
    pub fn check(&self) -> Result<(), String> {
        let l = self.scale().0;
        if !(l.is_finite() && l.min_channel() >= 0.0) {
            return Err(format!("sky radiance {} must be finite and non-negative", RgbText(l)));
        }
        if l.max_channel() > MAX_SKY_RADIANCE {
            return Err(format!("sky radiance {} exceeds {MAX_SKY_RADIANCE} W/(m² sr)", RgbText(l)));
        }
        Ok(())
    }
}

/// Reads `L`, `R,G,B`, `overcast:L` or `overcast:R,G,B` (radiance in W·m⁻²·sr⁻¹), checked with
/// [`Sky::check`].
impl std::str::FromStr for Sky {
    type Err = String;
    fn from_str(s: &str) -> Result<Sky, String> {
        let t = s.trim();
        let (overcast, value) = match t.split_once(':') {
            Some((kind, v)) if kind.trim().eq_ignore_ascii_case("overcast") => (true, v),
            Some((kind, _)) => return Err(format!("sky {s:?}: unknown kind {kind:?} (only `overcast:` has one)")),
            None => (false, t),
        };
        let numbers: Vec<f64> = value
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("sky {s:?}: expected a radiance `L` or `R,G,B`"))?;
        let l = match numbers[..] {
            [v] => Rgb::splat(v),
            [r, g, b] => Rgb::new(r, g, b),
            _ => return Err(format!("sky {s:?}: expected one radiance or three (R,G,B)")),
        };
        let sky = if overcast { Sky::Overcast(Radiance(l)) } else { Sky::Uniform(Radiance(l)) };
        sky.check().map_err(|e| format!("sky {s:?}: {e}"))?;
        Ok(sky)
    }
}

impl std::fmt::Display for Sky {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if let Sky::Overcast(_) = self {
            f.write_str("overcast:")?;
        }
        write!(f, "{}", RgbText(self.scale().0))
    }
}

/// `L` for a grey triple, `R,G,B` otherwise (each the shortest text that reads back the same).
struct RgbText(Rgb);

impl std::fmt::Display for RgbText {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let c = self.0;
        if c.r == c.g && c.g == c.b {
            write!(f, "{}", c.r)
        } else {
            write!(f, "{},{},{}", c.r, c.g, c.b)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `∫ g(ω) max(0, n·ω) dω` by the midpoint rule in (θ, φ) about the zenith.
    fn quadrature(sky: &Sky, n: DVec3) -> f64 {
        let (nt, np) = (400, 800);
        let mut sum = 0.0;
        for i in 0..nt {
            let t = (i as f64 + 0.5) / nt as f64 * PI;
            for j in 0..np {
                let p = (j as f64 + 0.5) / np as f64 * 2.0 * PI;
                // Zenith along +Y.
                let w = DVec3::new(t.sin() * p.cos(), t.cos(), t.sin() * p.sin());
                sum += sky.shape(w) * n.dot(w).max(0.0) * t.sin() * (PI / nt as f64) * (2.0 * PI / np as f64);
            }
        }
        sum
    }

    #[test]
    fn open_factors_match_quadrature() {
        for sky in [Sky::Uniform(Radiance(Rgb::ONE)), Sky::Overcast(Radiance(Rgb::ONE))] {
            for alpha in [0.0f64, 0.3, 1.0, std::f64::consts::FRAC_PI_2, 2.0, 3.0, PI] {
                let n = DVec3::new(alpha.sin(), alpha.cos(), 0.0);
                let (exact, q) = (sky.open_factor(n), quadrature(&sky, n));
                assert!((exact - q).abs() < 2e-4, "{sky:?} at {alpha}: {exact} vs {q}");
            }
        }
        // A horizontal surface under the overcast sky: 7π/9 (RADIOSITY.md §9).
        let up = Sky::Overcast(Radiance(Rgb::ONE)).open_factor(ZENITH);
        assert!((up - 7.0 * PI / 9.0).abs() < 1e-12);
    }

    #[test]
    fn skies_read_and_write_one_way() {
        for (text, sky) in [
            ("2", Sky::Uniform(Radiance(Rgb::splat(2.0)))),
            ("0.5,1,2", Sky::Uniform(Radiance(Rgb::new(0.5, 1.0, 2.0)))),
            ("overcast:3.25", Sky::Overcast(Radiance(Rgb::splat(3.25)))),
            ("overcast:1,2,3", Sky::Overcast(Radiance(Rgb::new(1.0, 2.0, 3.0)))),
        ] {
            assert_eq!(text.parse::<Sky>().unwrap(), sky);
            assert_eq!(sky.to_string(), text);
        }
        assert_eq!(" Overcast: 1 ".parse::<Sky>().unwrap(), Sky::Overcast(Radiance(Rgb::ONE)));
        for bad in ["", "x", "1,2", "-1", "inf", "NaN", "sunny:1", "overcast:", "2e9"] {
            assert!(bad.parse::<Sky>().is_err(), "{bad:?}");
        }
    }
}

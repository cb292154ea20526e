//! RGB triples and the two radiometric quantities hemirad moves around.
//!
//! Every light quantity is carried per RGB channel; form factors are scalar (geometry only).
//! Two quantities must never be confused (docs/references.md §5):
//!
//! * [`Radiance`] `L` in W·m⁻²·sr⁻¹ — what glTF's `emissiveFactor × emissiveStrength` gives and what a
//!   camera pixel (EXR) records;
//! * [`Radiosity`] `B = πL` in W/m² — the exitance of a Lambertian surface, which the solver shoots.

use std::f64::consts::PI;
use std::ops::{Add, AddAssign, Div, Mul, Sub, SubAssign};

/// A linear RGB triple (f64: the solver accumulates energy in double precision).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Rgb {
    pub r: f64,
    pub g: f64,
    pub b: f64,
}

impl Rgb {
    pub const ZERO: Rgb = Rgb::new(0.0, 0.0, 0.0);
    pub const ONE: Rgb = Rgb::new(1.0, 1.0, 1.0);

    pub const fn new(r: f64, g: f64, b: f64) -> Self {
        Rgb { r, g, b }
    }

    pub const fn splat(v: f64) -> Self {
        Rgb::new(v, v, v)
    }

    pub fn from_f32(c: [f32; 3]) -> Self {
        Rgb::new(f64::from(c[0]), f64::from(c[1]), f64::from(c[2]))
    }

    pub fn to_f32(self) -> [f32; 3] {
        [self.r as f32, self.g as f32, self.b as f32]
    }

    pub fn from_array([r, g, b]: [f64; 3]) -> Rgb {
        Rgb::new(r, g, b)
    }

    pub fn to_array(self) -> [f64; 3] {
        [self.r, self.g, self.b]
    }

    /// The scalar the shooter is chosen by and convergence is measured in: the channel sum
    /// (Chen, Graphics Gems II). Any positive weighting gives the same fixed point (docs/references.md §2.1).
    pub fn sum(self) -> f64 {
        self.r + self.g + self.b
    }

    pub fn max_channel(self) -> f64 {
        self.r.max(self.g).max(self.b)
    }

    pub fn min_channel(self) -> f64 {
        self.r.min(self.g).min(self.b)
    }

    /// Rec. 709 / sRGB relative luminance of a linear triple.
    pub fn luminance(self) -> f64 {
        0.2126 * self.r + 0.7152 * self.g + 0.0722 * self.b
    }

    pub fn is_finite(self) -> bool {
        self.r.is_finite() && self.g.is_finite() && self.b.is_finite()
    }

    pub fn map(self, f: impl Fn(f64) -> f64) -> Rgb {
        Rgb::new(f(self.r), f(self.g), f(self.b))
    }

    /// Channel-wise `f(self, other)`.
    pub fn zip(self, o: Rgb, f: impl Fn(f64, f64) -> f64) -> Rgb {
        Rgb::new(f(self.r, o.r), f(self.g, o.g), f(self.b, o.b))
    }

    pub fn clamp(self, lo: f64, hi: f64) -> Rgb {
        self.map(|c| c.clamp(lo, hi))
    }
}

impl Add for Rgb {
    type Output = Rgb;
    fn add(self, o: Rgb) -> Rgb {
        Rgb::new(self.r + o.r, self.g + o.g, self.b + o.b)
    }
}

impl AddAssign for Rgb {
    fn add_assign(&mut self, o: Rgb) {
        self.r += o.r;
        self.g += o.g;
        self.b += o.b;
    }
}

impl Sub for Rgb {
    type Output = Rgb;
    fn sub(self, o: Rgb) -> Rgb {
        Rgb::new(self.r - o.r, self.g - o.g, self.b - o.b)
    }
}

impl SubAssign for Rgb {
    fn sub_assign(&mut self, o: Rgb) {
        self.r -= o.r;
        self.g -= o.g;
        self.b -= o.b;
    }
}

/// Component-wise product (reflectance × radiosity).
impl Mul for Rgb {
    type Output = Rgb;
    fn mul(self, o: Rgb) -> Rgb {
        Rgb::new(self.r * o.r, self.g * o.g, self.b * o.b)
    }
}

impl Mul<f64> for Rgb {
    type Output = Rgb;
    fn mul(self, k: f64) -> Rgb {
        Rgb::new(self.r * k, self.g * k, self.b * k)
    }
}

impl Div<f64> for Rgb {
    type Output = Rgb;
    fn div(self, k: f64) -> Rgb {
        Rgb::new(self.r / k, self.g / k, self.b / k)
    }
}

/// Declares a radiometric quantity: an RGB triple with a unit, added and scaled only with its own
/// kind, so that radiance, radiosity and power cannot be mixed up by accident. Conversions between
/// kinds are named methods that state the physics (`B = πL`, `Φ = B A`).
macro_rules! quantity {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Clone, Copy, Debug, Default, PartialEq)]
        pub struct $name(pub Rgb);

        impl $name {
            pub const ZERO: $name = $name(Rgb::ZERO);

            /// The channel sum (the scalar shooters are chosen by and convergence is measured in).
            pub fn sum(self) -> f64 {
                self.0.sum()
            }

            pub fn max_channel(self) -> f64 {
                self.0.max_channel()
            }

            pub fn is_finite(self) -> bool {
                self.0.is_finite()
            }

            /// The same quantity with each channel weighted by a dimensionless factor (a
            /// reflectance, a fraction).
            pub fn scaled(self, k: Rgb) -> $name {
                $name(k * self.0)
            }

            pub fn map(self, f: impl Fn(f64) -> f64) -> $name {
                $name(self.0.map(f))
            }
        }

        /// Read access to the channels (`b.r`, `b.min_channel()`); arithmetic stays within the
        /// kind.
        impl std::ops::Deref for $name {
            type Target = Rgb;
            fn deref(&self) -> &Rgb {
                &self.0
            }
        }

        impl Add for $name {
            type Output = $name;
            fn add(self, o: $name) -> $name {
                $name(self.0 + o.0)
            }
        }

        impl AddAssign for $name {
            fn add_assign(&mut self, o: $name) {
                self.0 += o.0;
            }
        }

        impl Sub for $name {
            type Output = $name;
            fn sub(self, o: $name) -> $name {
                $name(self.0 - o.0)
            }
        }

        impl SubAssign for $name {
            fn sub_assign(&mut self, o: $name) {
                self.0 -= o.0;
            }
        }

        impl Mul<f64> for $name {
            type Output = $name;
            fn mul(self, k: f64) -> $name {
                $name(self.0 * k)
            }
        }

        impl Div<f64> for $name {
            type Output = $name;
            fn div(self, k: f64) -> $name {
                $name(self.0 / k)
            }
        }
    };
}

quantity!(
    /// Radiance `L`, W·m⁻²·sr⁻¹ per channel: what glTF emission and a camera pixel hold.
    Radiance
);
quantity!(
    /// Radiosity (exitance) `B`, W/m² per channel: what the solver stores per element. For a
    /// Lambertian surface `B = πL`.
    Radiosity
);
quantity!(
    /// Irradiance `H`, W/m² per channel: light arriving at a surface (a Lambertian surface of
    /// reflectance ρ reflects `B = ρH`).
    Irradiance
);
quantity!(
    /// Power (flux) `Φ`, W per channel: what the solver shoots and conserves.
    Power
);

impl Radiance {
    /// `B = πL` (Lambertian exitance of a surface of uniform radiance).
    pub fn to_radiosity(self) -> Radiosity {
        Radiosity(self.0 * PI)
    }
}

impl Radiosity {
    /// `L = B/π`.
    pub fn to_radiance(self) -> Radiance {
        Radiance(self.0 / PI)
    }

    /// `Φ = B A`: the power leaving `area` m².
    pub fn over_area(self, area: f64) -> Power {
        Power(self.0 * area)
    }
}

impl Irradiance {
    /// `B = ρH`: what a Lambertian surface of reflectance ρ sends back out.
    pub fn reflected(self, reflectance: Rgb) -> Radiosity {
        Radiosity(reflectance * self.0)
    }

    /// `Φ = H A`: the power arriving on `area` m².
    pub fn over_area(self, area: f64) -> Power {
        Power(self.0 * area)
    }
}

impl Power {
    /// `B = Φ / A`: power spread evenly over `area` m², as exitance.
    pub fn per_area(self, area: f64) -> Radiosity {
        Radiosity(self.0 / area)
    }

    /// `H = Φ / A`: power spread evenly over `area` m², as irradiance.
    pub fn irradiance_over(self, area: f64) -> Irradiance {
        Irradiance(self.0 / area)
    }

    /// Σ |channel| (work left, counting power handed out in advance by overshooting too).
    pub fn abs_sum(self) -> f64 {
        self.0.r.abs() + self.0.g.abs() + self.0.b.abs()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radiance_radiosity_round_trip() {
        let l = Radiance(Rgb::new(17.0, 12.0, 4.0));
        let b = l.to_radiosity();
        assert!((b.0.r - 53.407_075).abs() < 1e-5, "{b:?}");
        let back = b.to_radiance();
        assert!((back.0 - l.0).sum().abs() < 1e-12);
    }
}

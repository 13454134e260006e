//! Muscle force after Stern's biomechanical model (the paper's eq. 26).
//!
//! An idealized bone-muscle system: two bones meet at a joint with angle
//! `theta`; the muscle runs between attachment points at distances `B` and
//! `C` from the joint, so its length is
//! `L = sqrt(B^2 + C^2 - 2 B C cos(theta))` and
//! `dL/dt = B C sin(theta) theta' / L`. Shortening velocity is
//! `v = -dL/dt` (closing the joint shortens the muscle; eq. 26's
//! `(1/Ki) (1/(B/C + 2 + C/B)) sin(theta) theta'` is `|v| / (B + C)`).
//!
//! Force (Hill's force-velocity relation with a length-tension factor):
//! `P = (P0 fl(L) + a) / (v / (j Y L0) + 1) - a`, times the activation in
//! [0, 1]. `b = j Y L0` is Hill's constant b in m/s (j in contractile-tissue
//! lengths per second, Y the contractile fraction of the muscle length),
//! `a` is Hill's constant a in newtons, and the force vanishes at the maximum
//! shortening speed `v_max = b P0 fl / a`.
//!
//! Choices (documented, not fitted):
//! - `fl(L)`: a parabola on the normalized length `l = L / L0`,
//!   `fl = 1 - ((l - 1) / 0.5)^2`, clipped at 0, so tension is maximal at the
//!   optimal length and vanishes at 0.5 L0 and 1.5 L0 — the shape of the
//!   active length-tension curve of Gordon, Huxley & Julian (J. Physiol. 184,
//!   1966) that Stern's "effect of length on tension" describes.
//! - lengthening (v < 0): Hill's hyperbola is not valid; the force rises
//!   along it but is capped at 1.8 P0 fl (the eccentric plateau reported by
//!   Katz, J. Physiol. 96, 1939).
//! - defaults: `a = 0.25 P0` (Hill, Proc. R. Soc. B 126, 1938:
//!   a/P0 = 0.25 for frog sartorius), `j = 2.5` lengths/s so that
//!   `v_max = j Y L0 / 0.25 = 10 Y L0` per second, the order of mammalian
//!   fast muscle at body temperature (Zajac, Crit. Rev. Biomed. Eng. 17,
//!   1989: v_max ~ 10 L0/s), `Y = 0.8`, and `P0 = 30 N`, `B = 0.01 m`,
//!   `C = 0.04 m`, `L0 = 0.04 m` — anconeus-sized (a short muscle close to
//!   the elbow joint).

use anyhow::{bail, Result};

/// Parameters of one muscle (SI units).
#[derive(Debug, Clone, PartialEq)]
pub struct MuscleParams {
    /// Maximum isometric force at optimal length, N.
    pub p0: f64,
    /// Distance joint -> first attachment, m.
    pub b: f64,
    /// Distance joint -> second attachment, m.
    pub c: f64,
    /// Optimal muscle length, m.
    pub l0: f64,
    /// Hill constant a, N.
    pub hill_a: f64,
    /// Maximum-speed constant j, contractile lengths per second.
    pub j: f64,
    /// Contractile fraction Y of the muscle length at L0.
    pub y: f64,
    /// Activation in [0, 1].
    pub activation: f64,
}

impl Default for MuscleParams {
    fn default() -> Self {
        MuscleParams {
            p0: 30.0,
            b: 0.01,
            c: 0.04,
            l0: 0.04,
            hill_a: 0.25 * 30.0,
            j: 2.5,
            y: 0.8,
            activation: 1.0,
        }
    }
}

/// Upper bound of the lengthening force relative to `P0 fl`.
pub const ECCENTRIC_CAP: f64 = 1.8;

impl MuscleParams {
    /// Check ranges; the message names the scenario key.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("p0", self.p0),
            ("b", self.b),
            ("c", self.c),
            ("l0", self.l0),
            ("hill_a", self.hill_a),
            ("j", self.j),
            ("y", self.y),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                bail!("muscle parameter {name}: expected a positive number, found {v}");
            }
        }
        if self.y > 1.0 {
            bail!(
                "muscle parameter y: the contractile fraction must be in (0, 1], found {}",
                self.y
            );
        }
        if !(0.0..=1.0).contains(&self.activation) {
            bail!(
                "muscle parameter activation: expected a value in [0, 1], found {}",
                self.activation
            );
        }
        Ok(())
    }

    /// Muscle length at joint angle `theta` (rad).
    pub fn length(&self, theta: f64) -> f64 {
        (self.b * self.b + self.c * self.c - 2.0 * self.b * self.c * theta.cos())
            .max(0.0)
            .sqrt()
    }

    /// Shortening velocity (m/s, positive when shortening) at angle `theta`
    /// moving at `theta_rate` (rad/s).
    pub fn shortening_velocity(&self, theta: f64, theta_rate: f64) -> f64 {
        let l = self.length(theta);
        if l <= 0.0 {
            return 0.0;
        }
        -self.b * self.c * theta.sin() * theta_rate / l
    }

    /// Hill's constant b, m/s.
    pub fn hill_b(&self) -> f64 {
        self.j * self.y * self.l0
    }

    /// Maximum shortening speed at length `l`, m/s (force zero there).
    pub fn max_speed(&self, l: f64) -> f64 {
        self.hill_b() * self.p0 * force_length(l / self.l0) / self.hill_a
    }

    /// Active force (N, activation applied) at length `l` and shortening
    /// velocity `v`.
    pub fn force(&self, l: f64, v: f64) -> f64 {
        let iso = self.p0 * force_length(l / self.l0);
        let a = self.hill_a;
        let p = (iso + a) / (v / self.hill_b() + 1.0) - a;
        let p = if v < 0.0 {
            // Past the hyperbola's pole (v <= -b) the formula flips sign; the
            // cap applies there too.
            if v <= -self.hill_b() {
                ECCENTRIC_CAP * iso
            } else {
                p.min(ECCENTRIC_CAP * iso)
            }
        } else {
            p.max(0.0)
        };
        self.activation * p
    }

    /// Force at joint angle `theta` moving at `theta_rate`.
    pub fn force_at_angle(&self, theta: f64, theta_rate: f64) -> f64 {
        self.force(
            self.length(theta),
            self.shortening_velocity(theta, theta_rate),
        )
    }
}

/// Active force-length factor at normalized length `l = L / L0`.
pub fn force_length(l: f64) -> f64 {
    let x = (l - 1.0) / 0.5;
    (1.0 - x * x).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn isometric_gives_p0_times_force_length() {
        let m = MuscleParams::default();
        for l_rel in [0.6, 0.8, 1.0, 1.2, 1.4] {
            let l = l_rel * m.l0;
            let p = m.force(l, 0.0);
            assert!(
                (p - m.p0 * force_length(l_rel)).abs() < 1e-12 * m.p0,
                "l={l_rel}: {p}"
            );
        }
        assert!((m.force(m.l0, 0.0) - m.p0).abs() < 1e-12);
        // A fixed joint (theta' = 0) is isometric too.
        let theta = 1.3;
        let l = m.length(theta);
        assert!((m.force_at_angle(theta, 0.0) - m.p0 * force_length(l / m.l0)).abs() < 1e-12);
    }

    #[test]
    fn force_falls_monotonically_with_shortening_speed_and_vanishes_at_max() {
        let m = MuscleParams::default();
        let vmax = m.max_speed(m.l0);
        let mut last = f64::INFINITY;
        for i in 0..=100 {
            let v = vmax * i as f64 / 100.0;
            let p = m.force(m.l0, v);
            assert!(p < last, "not decreasing at v={v}: {p} >= {last}");
            last = p;
        }
        assert!(m.force(m.l0, vmax).abs() < 1e-9 * m.p0);
        assert_eq!(m.force(m.l0, 2.0 * vmax), 0.0);
        // Hill's hyperbola: (P + a)(v + b) = (P0 + a) b.
        let v = 0.3 * vmax;
        let p = m.force(m.l0, v);
        let lhs = (p + m.hill_a) * (v + m.hill_b());
        let rhs = (m.p0 + m.hill_a) * m.hill_b();
        assert!((lhs - rhs).abs() < 1e-12 * rhs);
    }

    #[test]
    fn geometry_length_and_velocity() {
        let m = MuscleParams::default();
        // Right angle: Pythagoras.
        let l = m.length(std::f64::consts::FRAC_PI_2);
        assert!((l - (m.b * m.b + m.c * m.c).sqrt()).abs() < 1e-15);
        // v = -dL/dt by a central difference in time.
        let (theta, rate, h) = (1.1, 2.0, 1e-6);
        let dl = (m.length(theta + rate * h) - m.length(theta - rate * h)) / (2.0 * h);
        assert!((m.shortening_velocity(theta, rate) + dl).abs() < 1e-8);
        // Eq. 26's term equals |v| / (B + C) with Ki = L / (B + C).
        let ki = m.length(theta) / (m.b + m.c);
        let term = (1.0 / ki) * (1.0 / (m.b / m.c + 2.0 + m.c / m.b)) * theta.sin() * rate;
        assert!((term - m.shortening_velocity(theta, rate).abs() / (m.b + m.c)).abs() < 1e-12);
    }

    #[test]
    fn activation_scales_and_lengthening_is_capped() {
        let mut m = MuscleParams {
            activation: 0.5,
            ..Default::default()
        };
        assert!((m.force(m.l0, 0.0) - 0.5 * m.p0).abs() < 1e-12);
        m.activation = 1.0;
        let p = m.force(m.l0, -10.0 * m.hill_b());
        assert!((p - ECCENTRIC_CAP * m.p0).abs() < 1e-12);
        assert!(m.force(m.l0, -0.01 * m.hill_b()) > m.p0);
        assert!(MuscleParams {
            y: 1.5,
            ..Default::default()
        }
        .validate()
        .is_err());
    }
}

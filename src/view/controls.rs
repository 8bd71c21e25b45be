//! The viewer's controls without a window: a fly camera moved by keys, mouse drags and the
//! wheel, the keys that change the shading, beam, blur and LOD, and the scripted input that
//! drives the same handlers in tests (docs/VIEWER.md lists the controls).

use std::path::Path;

use glam::DVec3;
use serde::Deserialize;

use crate::render::{Camera, Shade, TracerOptions};

/// Degrees of turn per pixel of mouse drag.
pub const DEGREES_PER_PIXEL: f64 = 0.25;
/// Factor of the flying speed per wheel notch.
pub const WHEEL_FACTOR: f64 = 1.25;
/// Pitch is kept within this many degrees of straight up or down.
pub const MAX_PITCH_DEGREES: f64 = 89.0;
/// The LOD steps of `[` and `]`, in pixels (0: to the leaves).
pub const LOD_STEPS: [f32; 7] = [0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0];

/// A key the viewer knows (named as in docs/VIEWER.md and in input scripts).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
pub enum Key {
    W,
    A,
    S,
    D,
    Q,
    E,
    /// Shading modes: colour, normal, depth, iterations, level.
    #[serde(rename = "1")]
    Shade1,
    #[serde(rename = "2")]
    Shade2,
    #[serde(rename = "3")]
    Shade3,
    #[serde(rename = "4")]
    Shade4,
    #[serde(rename = "5")]
    Shade5,
    /// Beam on/off.
    B,
    /// Blur on/off.
    L,
    /// Coarser / finer LOD.
    #[serde(rename = "]")]
    LodUp,
    #[serde(rename = "[")]
    LodDown,
    /// Print and save the camera.
    C,
    /// Save a screenshot.
    P,
    Escape,
}

/// What a key press asks of the viewer besides moving.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Action {
    /// Nothing besides the camera or the tracer options.
    None,
    /// The tracer options changed.
    Options,
    SaveCamera,
    Screenshot,
    Quit,
}

/// A fly camera: position, view direction and the world's up, the field of view and the
/// flying speed (world units per second); the keys held.
#[derive(Clone, Debug)]
pub struct FlyCamera {
    pub eye: DVec3,
    /// Unit view direction.
    pub forward: DVec3,
    /// Unit up (yaw turns about it).
    pub up: DVec3,
    pub fov: f64,
    /// Distance to the look-at point of the camera it started from (kept for saved cameras).
    pub focus: f64,
    pub speed: f64,
    held: [bool; 6],
}

impl FlyCamera {
    /// Start at `c`, flying at `speed` world units per second.
    pub fn new(c: &Camera, speed: f64) -> FlyCamera {
        let eye = DVec3::from_array(c.eye);
        let to = DVec3::from_array(c.look_at) - eye;
        let up = DVec3::from_array(c.up).normalize();
        FlyCamera {
            eye,
            forward: to.normalize(),
            up,
            fov: c.fov,
            focus: to.length(),
            speed,
            held: [false; 6],
        }
    }

    /// The camera to render (and to save: `esvo render --camera` takes it).
    pub fn camera(&self) -> Camera {
        Camera {
            eye: self.eye.to_array(),
            look_at: (self.eye + self.forward * self.focus).to_array(),
            up: self.up.to_array(),
            fov: self.fov,
        }
    }

    /// Unit right vector (forward × up).
    pub fn right(&self) -> DVec3 {
        self.forward.cross(self.up).normalize()
    }

    /// A movement key went down or up; other keys are ignored here.
    pub fn set_key(&mut self, key: Key, down: bool) {
        let i = match key {
            Key::W => 0,
            Key::S => 1,
            Key::A => 2,
            Key::D => 3,
            Key::Q => 4,
            Key::E => 5,
            _ => return,
        };
        self.held[i] = down;
    }

    /// Fly for `dt` seconds with the keys held: W/S along the view direction, A/D along the
    /// right vector, Q/E along up, at [`FlyCamera::speed`].
    pub fn advance(&mut self, dt: f64) {
        let axis =
            |p: usize, n: usize| f64::from(self.held[p] as u8) - f64::from(self.held[n] as u8);
        let v = self.forward * axis(0, 1) + self.right() * axis(3, 2) + self.up * axis(5, 4);
        self.eye += v * (self.speed * dt);
    }

    /// A mouse drag by (dx, dy) pixels: turn right by dx and down by dy times
    /// [`DEGREES_PER_PIXEL`], the pitch kept within [`MAX_PITCH_DEGREES`].
    pub fn drag(&mut self, dx: f64, dy: f64) {
        let yaw = (-dx * DEGREES_PER_PIXEL).to_radians();
        let f = rotate(self.forward, self.up, yaw);
        let pitch = f.dot(self.up).clamp(-1.0, 1.0).asin();
        let limit = MAX_PITCH_DEGREES.to_radians();
        let p = (pitch - (dy * DEGREES_PER_PIXEL).to_radians()).clamp(-limit, limit);
        let h = (f - self.up * f.dot(self.up)).normalize();
        self.forward = (h * p.cos() + self.up * p.sin()).normalize();
    }

    /// Wheel notches: the speed times [`WHEEL_FACTOR`] per notch up, divided per notch down.
    pub fn wheel(&mut self, notches: f64) {
        self.speed *= WHEEL_FACTOR.powf(notches);
    }
}

/// `v` turned by `angle` radians about the unit axis `k` (Rodrigues).
fn rotate(v: DVec3, k: DVec3, angle: f64) -> DVec3 {
    let (s, c) = angle.sin_cos();
    v * c + k.cross(v) * s + k * k.dot(v) * (1.0 - c)
}

/// A key press that changes the tracer options or asks for an action.
pub fn press(key: Key, opts: &mut TracerOptions) -> Action {
    let shade = |s: Shade, o: &mut TracerOptions| {
        o.shade = s;
        Action::Options
    };
    match key {
        Key::Shade1 => shade(Shade::Color, opts),
        Key::Shade2 => shade(Shade::Normal, opts),
        Key::Shade3 => shade(Shade::Depth, opts),
        Key::Shade4 => shade(Shade::Iterations, opts),
        Key::Shade5 => shade(Shade::Level, opts),
        Key::B => {
            opts.beam = !opts.beam;
            Action::Options
        }
        Key::L => {
            opts.blur = !opts.blur;
            Action::Options
        }
        Key::LodUp | Key::LodDown => {
            let i = LOD_STEPS
                .iter()
                .position(|&s| s >= opts.lod)
                .unwrap_or(LOD_STEPS.len() - 1);
            let j = if key == Key::LodUp {
                (i + 1).min(LOD_STEPS.len() - 1)
            } else {
                i.saturating_sub(1)
            };
            opts.lod = LOD_STEPS[j];
            Action::Options
        }
        Key::C => Action::SaveCamera,
        Key::P => Action::Screenshot,
        Key::Escape => Action::Quit,
        _ => Action::None,
    }
}

/// One scripted input event, applied at the start of frame `frame` (0-based) through the
/// same handlers as the window's events.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScriptEvent {
    pub frame: u32,
    /// A key going down (`"down": true`, the default) or up.
    #[serde(default)]
    pub key: Option<Key>,
    #[serde(default = "yes")]
    pub down: bool,
    /// A mouse drag by [dx, dy] pixels.
    #[serde(default)]
    pub drag: Option<[f64; 2]>,
    /// Wheel notches (positive: up).
    #[serde(default)]
    pub wheel: Option<f64>,
}

fn yes() -> bool {
    true
}

/// Read an input script: a JSON list of [`ScriptEvent`]s, in frame order.
pub fn read_script(path: &Path) -> Result<Vec<ScriptEvent>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let events: Vec<ScriptEvent> = serde_json::from_str(&text)
        .map_err(|e| format!("{}: not an input script: {e}", path.display()))?;
    if let Some(w) = events.windows(2).find(|w| w[1].frame < w[0].frame) {
        return Err(format!(
            "{}: events out of frame order (frame {} after {})",
            path.display(),
            w[1].frame,
            w[0].frame
        ));
    }
    for (i, e) in events.iter().enumerate() {
        let n = e.key.is_some() as u8 + e.drag.is_some() as u8 + e.wheel.is_some() as u8;
        if n != 1 {
            return Err(format!(
                "{}: event {i}: expected exactly one of \"key\", \"drag\", \"wheel\"",
                path.display()
            ));
        }
        let finite = e.drag.is_none_or(|d| d.iter().all(|v| v.is_finite()))
            && e.wheel.is_none_or(f64::is_finite);
        if !finite {
            return Err(format!(
                "{}: event {i}: not a finite number",
                path.display()
            ));
        }
    }
    Ok(events)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> FlyCamera {
        FlyCamera::new(
            &Camera {
                eye: [0.0, 0.0, 5.0],
                look_at: [0.0, 0.0, 0.0],
                up: [0.0, 1.0, 0.0],
                fov: 60.0,
            },
            2.0,
        )
    }

    #[test]
    fn keys_fly_along_the_view_right_and_up() {
        let mut c = cam();
        c.set_key(Key::W, true);
        c.advance(0.5);
        assert!(
            (c.eye - DVec3::new(0.0, 0.0, 4.0)).length() < 1e-12,
            "{:?}",
            c.eye
        );
        c.set_key(Key::W, false);
        c.set_key(Key::D, true);
        c.set_key(Key::E, true);
        c.advance(1.0);
        assert!(
            (c.eye - DVec3::new(2.0, 2.0, 4.0)).length() < 1e-12,
            "{:?}",
            c.eye
        );
        // Opposite keys cancel.
        c.set_key(Key::A, true);
        c.set_key(Key::Q, true);
        c.advance(1.0);
        assert!((c.eye - DVec3::new(2.0, 2.0, 4.0)).length() < 1e-12);
    }

    #[test]
    fn drags_turn_and_the_pitch_stops_short_of_the_pole() {
        let mut c = cam();
        // 360 pixels right = 90 degrees: looking down -z, then towards +x.
        c.drag(360.0, 0.0);
        assert!((c.forward - DVec3::X).length() < 1e-12, "{:?}", c.forward);
        c.drag(0.0, -10_000.0);
        let pitch = c.forward.dot(c.up).asin().to_degrees();
        assert!((pitch - MAX_PITCH_DEGREES).abs() < 1e-9, "{pitch}");
        let saved = c.camera();
        let back = FlyCamera::new(&saved, 1.0);
        assert!((back.forward - c.forward).length() < 1e-12);
        assert!((back.eye - c.eye).length() < 1e-12);
    }

    #[test]
    fn keys_change_the_tracer_options() {
        let mut o = TracerOptions::default();
        let beam = o.beam;
        assert_eq!(press(Key::B, &mut o), Action::Options);
        assert_eq!(o.beam, !beam);
        press(Key::Shade5, &mut o);
        assert_eq!(o.shade, Shade::Level);
        o.lod = 1.0;
        press(Key::LodUp, &mut o);
        assert_eq!(o.lod, 2.0);
        for _ in 0..10 {
            press(Key::LodDown, &mut o);
        }
        assert_eq!(o.lod, 0.0);
        assert_eq!(press(Key::P, &mut o), Action::Screenshot);
        assert_eq!(press(Key::W, &mut o), Action::None);
        let mut c = cam();
        c.wheel(2.0);
        assert!((c.speed - 2.0 * 1.5625).abs() < 1e-12);
    }

    #[test]
    fn scripts_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.json");
        std::fs::write(&p, r#"[{"frame": 0, "key": "W"}, {"frame": 3, "key": "W", "down": false}, {"frame": 4, "drag": [10, -2]}, {"frame": 4, "key": "]"}]"#).unwrap();
        let s = read_script(&p).unwrap();
        assert_eq!(s.len(), 4);
        assert_eq!(s[3].key, Some(Key::LodUp));
        for bad in [
            r#"[{"frame": 2, "key": "W"}, {"frame": 1, "key": "W"}]"#,
            r#"[{"frame": 0}]"#,
            r#"[{"frame": 0, "key": "W", "wheel": 1}]"#,
            r#"[{"frame": 0, "key": "Z"}]"#,
            r#"{"frame": 0}"#,
        ] {
            std::fs::write(&p, bad).unwrap();
            assert!(read_script(&p).is_err(), "{bad}");
        }
    }
}

//! Offscreen frames of an env's state: MuJoCo's own renderer on a headless EGL context (Mesa's software
//! device where there is no GPU; `deploy/setup.sh` installs Debian's libegl1, libegl-mesa0 and
//! libgl1-mesa-dri). It draws a render model: the task's MJCF with visual-only elements added (a
//! checkered floor, a sky, a light, the offscreen buffer's size); the physics model is not touched,
//! and a test steps both to the same bits. The camera tracks the torso from the side, as Gymnasium's
//! `render_mode="rgb_array"` does.

use mujoco_rs::prelude::{MjData, MjModel};
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_visualization::MjvCamera;

use super::{EnvId, Task, compile};
use crate::error::EnvError;

/// The render model's MJCF: the physics MJCF of `id` with visual-only elements, for frames of
/// `width` × `height`.
pub fn render_xml(id: EnvId, width: usize, height: usize) -> String {
    let xml = super::model_xml(id);
    let visual = format!(
        r#"
  <visual>
    <global offwidth="{width}" offheight="{height}"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.5 0.5 0.5"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.4 0.6 0.8" rgb2="0 0 0" width="256" height="256"/>
    <texture name="checker" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.15 0.2" width="256" height="256" mark="edge" markrgb="0.8 0.8 0.8"/>
    <material name="floor" texture="checker" texrepeat="1 1" texuniform="true" reflectance="0.1"/>
  </asset>"#
    );
    let open = xml.find("<mujoco").expect("an MJCF file");
    let end = open + xml[open..].find('>').expect("<mujoco ...>") + 1;
    let mut out = format!("{}{visual}{}", &xml[..end], &xml[end..]);
    // A plane's size is drawn only (it collides everywhere): a floor to the horizon, 1 m squares.
    let floor_at = out
        .find(r#"<geom name="floor""#)
        .expect("every task's MJCF names its floor");
    let line_end = floor_at + out[floor_at..].find("/>").expect("a floor element");
    let floor = &out[floor_at..line_end];
    let size_at = floor.find(" size=\"").expect("the floor has a size");
    let size_end = size_at + 7 + floor[size_at + 7..].find('"').expect("a quoted size") + 1;
    let drawn = format!(
        r#"{} size="500 500 0.125" material="floor"{}"#,
        &floor[..size_at],
        &floor[size_end..]
    );
    out.replace_range(floor_at..line_end, &drawn);
    out.replacen(
        "<worldbody>",
        r#"<worldbody>
    <light name="sun" pos="0 0 4" dir="0 0 -1" directional="true" diffuse="0.6 0.6 0.6"/>"#,
        1,
    )
}

/// Renders frames of one env's states.
pub struct Frames {
    data: MjData<Box<MjModel>>,
    renderer: MjRenderer,
    width: usize,
    height: usize,
    dt: f64,
}

impl Frames {
    /// A renderer of `id` at `width` × `height`; an error (naming what is missing) where no EGL
    /// context can be made.
    pub fn new(id: EnvId, width: usize, height: usize) -> Result<Frames, EnvError> {
        let fail = |reason: String| EnvError::Render {
            env: id.to_string(),
            reason,
        };
        if width == 0 || height == 0 || width > 4096 || height > 4096 {
            return Err(fail(format!(
                "a frame of {width} x {height}: expected 1 to 4096 pixels each way"
            )));
        }
        let model = Box::new(compile(id, &render_xml(id, width, height))?);
        let mut camera = MjvCamera::new_tracking(1);
        // From the side (looking along +y), a little above, as far as the body is tall.
        camera.azimuth = 90.0;
        camera.elevation = -15.0;
        camera.distance = match id.task {
            Task::HalfCheetah => 4.0,
            Task::Hopper | Task::Walker2d => 3.5,
        };
        let renderer = MjRenderer::builder()
            .width(width as u32)
            .height(height as u32)
            .camera(camera)
            .build(&model)
            .map_err(|e| {
                fail(format!(
                    "no offscreen OpenGL context ({e}); rendering needs libEGL and Mesa \
                     (Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri; deploy/setup.sh does)"
                ))
            })?;
        let dt = model.ffi().opt.timestep * id.spec().frame_skip as f64;
        let data = MjData::new(model);
        Ok(Frames {
            data,
            renderer,
            width,
            height,
            dt,
        })
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Simulated seconds per env step.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The frame of state (qpos, qvel): RGB, rows top to bottom.
    pub fn frame(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<&[u8], EnvError> {
        let fail = |reason: String| EnvError::Render {
            env: "render".into(),
            reason,
        };
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        self.renderer
            .sync_data(&mut self.data)
            .map_err(|e| fail(format!("{e}")))?;
        self.renderer.render().map_err(|e| fail(format!("{e}")))?;
        self.renderer
            .rgb_flat()
            .ok_or_else(|| fail("no RGB buffer".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{Env, Variant};

    #[test]
    fn the_render_model_steps_as_the_physics_model_to_the_bit() {
        for task in [Task::Hopper, Task::Walker2d, Task::HalfCheetah] {
            let id = EnvId::new(task, Variant::V5);
            let render = std::sync::Arc::new(compile(id, &render_xml(id, 64, 48)).unwrap());
            let (mut a, mut b) = (
                Env::new(id, 3).unwrap(),
                Env::with_model(id, render, 3).unwrap(),
            );
            let (mut oa, mut ob) = (vec![0.0; id.obs_dim()], vec![0.0; id.obs_dim()]);
            for t in 0..200 {
                let action: Vec<f64> = (0..id.act_dim())
                    .map(|k| ((t * 7 + k * 3) as f64 * 0.37).sin())
                    .collect();
                let (sa, sb) = (a.step(&action, &mut oa), b.step(&action, &mut ob));
                assert_eq!(format!("{sa:?}"), format!("{sb:?}"), "{id} step {t}");
                assert_eq!(a.qpos(), b.qpos(), "{id} step {t}");
                if sa.is_ok_and(|s| s.done()) {
                    a.reset();
                    b.reset();
                }
            }
        }
    }
}

#[cfg(test)]
mod frame_tests {
    use super::*;
    use crate::env::{Env, Variant};

    /// The frame shows the body where the state puts it: frames of two states differ, a frame has
    /// the sky's, the floor's and the body's colours, and the same state renders the same frame.
    #[test]
    fn frames_show_the_state() {
        let id = EnvId::new(Task::Hopper, Variant::V5);
        let mut frames = Frames::new(id, 160, 120).unwrap();
        let mut env = Env::new(id, 0).unwrap();
        let first = frames.frame(env.qpos(), env.qvel()).unwrap().to_vec();
        assert_eq!(first.len(), 160 * 120 * 3);
        let mut obs = vec![0.0; id.obs_dim()];
        for _ in 0..15 {
            if env.step(&[1.0, -1.0, 1.0], &mut obs).unwrap().done() {
                break;
            }
        }
        let later = frames.frame(env.qpos(), env.qvel()).unwrap().to_vec();
        assert_ne!(first, later);
        if let Ok(dir) = std::env::var("PRC_FRAME_DUMP") {
            std::fs::write(format!("{dir}/frame.rgb"), &later).unwrap();
        }
        let colours: std::collections::BTreeSet<[u8; 3]> = later
            .chunks_exact(3)
            .map(|p| [p[0] / 32, p[1] / 32, p[2] / 32])
            .collect();
        assert!(colours.len() >= 4, "{colours:?}");
        let again = frames.frame(env.qpos(), env.qvel()).unwrap().to_vec();
        assert_eq!(again, later);
    }
}

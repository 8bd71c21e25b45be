//! `esvo view`: a window that ray casts a streamed octree every frame and flies a camera
//! through it (docs/VIEWER.md). The frames come from [`StreamedRenderer`] (any tracer back
//! end; the viewer's default is wgpu), within the memory budget and the per-frame update time;
//! [`present::Presenter`] puts each on the window. With a frame count it renders that many
//! frames (fixed time steps, an input script applied at its frames) and exits, for tests and
//! scripts.

pub mod controls;
pub mod present;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;
use winit::application::ApplicationHandler;
use winit::event::{ElementState, MouseButton, MouseScrollDelta, WindowEvent};
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop};
use winit::keyboard::{KeyCode, PhysicalKey};
use winit::window::{Window, WindowId};

use crate::render::{Backend, Camera, Rendered};
use crate::stream::path::{PathOptions, StreamedRenderer};
use controls::{Action, FlyCamera, Key, ScriptEvent};

/// The time step of a run with a frame count (seconds per frame).
pub const FIXED_STEP: f64 = 1.0 / 60.0;

/// What to view and how.
#[derive(Clone, Debug)]
pub struct ViewOptions {
    pub file: PathBuf,
    /// Budget, reader threads, update time per frame, tracer, and the frame size (the window's
    /// size at the start; a run with a frame count keeps it whatever the window does).
    pub stream: PathOptions,
    /// The camera at the start (default: a view framing the octree).
    pub camera: Option<Camera>,
    /// Render this many frames and exit.
    pub frames: Option<u32>,
    /// After the last frame, save it here (PNG, as `esvo render -o` writes it).
    pub screenshot: Option<PathBuf>,
    /// Input events applied at their frames.
    pub script: Vec<ScriptEvent>,
    /// Where the camera (C) and screenshot (P) keys write their files.
    pub save_dir: PathBuf,
    /// Flying speed in world units per second (default: a quarter of the octree's side).
    pub speed: Option<f64>,
}

/// What a viewer run did (`esvo view --json`).
#[derive(Clone, Debug, Serialize)]
pub struct ViewReport {
    pub file: PathBuf,
    /// The adapter that presented the frames.
    pub presenter: String,
    pub backend: String,
    pub frames: u32,
    pub width: u32,
    pub height: u32,
    /// Wall seconds of all frames, and per frame (mean).
    pub seconds: f64,
    pub frame_seconds_mean: f64,
    /// Rays of all frames over their trace time.
    pub mrays_per_s: f64,
    pub resident_bytes: u64,
    pub budget_bytes: u64,
    pub slices_resident: usize,
    pub slices_loaded: u64,
    /// The camera after the last frame (what the C key saves).
    pub camera: Camera,
    pub screenshot: Option<PathBuf>,
    /// Files the C and P keys wrote.
    pub saved: Vec<PathBuf>,
    /// Whether the tracer traced on the presenter's wgpu device (`--backend wgpu`): its image
    /// went to the window without leaving the device.
    pub shared_device: bool,
    /// wgpu devices opened in this run (tracer and window): 1 when they share one.
    pub wgpu_devices: u64,
    /// Frames whose image was copied from the tracer's device to the host (a screenshot's, or
    /// every frame where tracer and window do not share a device, or the blur runs).
    pub image_readbacks: u32,
    /// Frames whose image the window took from the host (uploaded to a texture).
    pub host_uploads: u32,
    /// Bytes copied from the tracer's device to the host over all frames.
    pub readback_bytes: u64,
}

/// Open the window and run until it closes (Escape, the window's close button) or the frame
/// count is reached.
pub fn run(opts: ViewOptions) -> Result<ViewReport, String> {
    let devices_before = crate::wgpu_trace::devices_opened();
    // A wgpu tracer is made on the window's device once there is a window (App::resumed);
    // until then the renderer holds a CPU tracer, which opens nothing.
    let share = opts.stream.tracer.backend == Backend::Wgpu;
    let mut first = opts.stream.clone();
    if share {
        first.tracer.backend = Backend::Cpu;
    }
    let renderer = StreamedRenderer::open(&opts.file, first)?;
    let t = renderer.transform();
    let start = opts.camera.unwrap_or_else(|| Camera::framing(&t));
    start.check().map_err(|e| format!("camera: {e}"))?;
    let speed = opts.speed.unwrap_or(t.size * 0.25);
    if !(speed > 0.0 && speed.is_finite()) {
        return Err(format!("--speed {speed}: expected a positive number"));
    }
    let event_loop = EventLoop::new().map_err(|e| {
        format!("window: cannot open the display ({e}); without one, run under xvfb-run")
    })?;
    event_loop.set_control_flow(ControlFlow::Poll);
    let mut app = App {
        fly: FlyCamera::new(&start, speed),
        width: opts.stream.width,
        height: opts.stream.height,
        tracer: opts.stream.tracer.clone(),
        opts,
        renderer,
        window: None,
        presenter: None,
        frame: 0,
        next_event: 0,
        last: None,
        began: None,
        dragging: false,
        cursor: None,
        error: None,
        rays: 0,
        trace_seconds: 0.0,
        slices_loaded: 0,
        saved: Vec::new(),
        shot: None,
        shot_pending: false,
        share,
        image_readbacks: 0,
        host_uploads: 0,
        readback_bytes: 0,
    };
    event_loop
        .run_app(&mut app)
        .map_err(|e| format!("window: {e}"))?;
    if let Some(e) = app.error.take() {
        return Err(e);
    }
    let seconds = app.began.map_or(0.0, |b| b.elapsed().as_secs_f64());
    let s = app.renderer.streamer();
    Ok(ViewReport {
        file: app.opts.file.clone(),
        presenter: app
            .presenter
            .as_ref()
            .map_or(String::new(), |p| p.adapter_name.clone()),
        backend: app.tracer.backend.name().to_string(),
        frames: app.frame,
        width: app.width,
        height: app.height,
        seconds,
        frame_seconds_mean: seconds / f64::from(app.frame.max(1)),
        mrays_per_s: if app.trace_seconds > 0.0 {
            app.rays as f64 / app.trace_seconds / 1e6
        } else {
            0.0
        },
        resident_bytes: s.resident_bytes(),
        budget_bytes: s.budget_bytes(),
        slices_resident: s.resident_slices().len(),
        slices_loaded: app.slices_loaded,
        camera: app.fly.camera(),
        screenshot: app.shot.take(),
        shared_device: app
            .presenter
            .as_ref()
            .is_some_and(|p| p.tracer_device().is_some()),
        wgpu_devices: crate::wgpu_trace::devices_opened() - devices_before,
        image_readbacks: app.image_readbacks,
        host_uploads: app.host_uploads,
        readback_bytes: app.readback_bytes,
        saved: app.saved,
    })
}

struct App {
    opts: ViewOptions,
    renderer: StreamedRenderer,
    fly: FlyCamera,
    tracer: crate::render::TracerOptions,
    width: u32,
    height: u32,
    window: Option<Arc<Window>>,
    presenter: Option<present::Presenter>,
    /// Frames rendered.
    frame: u32,
    /// The next script event.
    next_event: usize,
    last: Option<Instant>,
    began: Option<Instant>,
    dragging: bool,
    cursor: Option<(f64, f64)>,
    error: Option<String>,
    rays: u64,
    trace_seconds: f64,
    slices_loaded: u64,
    saved: Vec<PathBuf>,
    shot: Option<PathBuf>,
    /// The P key was pressed: save the next frame.
    shot_pending: bool,
    /// Trace on the window's wgpu device (`--backend wgpu`).
    share: bool,
    image_readbacks: u32,
    host_uploads: u32,
    readback_bytes: u64,
}

/// The viewer's key for a physical key.
fn key_of(code: KeyCode) -> Option<Key> {
    Some(match code {
        KeyCode::KeyW => Key::W,
        KeyCode::KeyA => Key::A,
        KeyCode::KeyS => Key::S,
        KeyCode::KeyD => Key::D,
        KeyCode::KeyQ => Key::Q,
        KeyCode::KeyE => Key::E,
        KeyCode::Digit1 => Key::Shade1,
        KeyCode::Digit2 => Key::Shade2,
        KeyCode::Digit3 => Key::Shade3,
        KeyCode::Digit4 => Key::Shade4,
        KeyCode::Digit5 => Key::Shade5,
        KeyCode::KeyB => Key::B,
        KeyCode::KeyL => Key::L,
        KeyCode::BracketRight => Key::LodUp,
        KeyCode::BracketLeft => Key::LodDown,
        KeyCode::KeyC => Key::C,
        KeyCode::KeyP => Key::P,
        KeyCode::Escape => Key::Escape,
        _ => return None,
    })
}

impl App {
    fn fail(&mut self, el: &ActiveEventLoop, e: String) {
        self.error.get_or_insert(e);
        el.exit();
    }

    /// A key went down or up (from the window or the script).
    fn key(&mut self, el: &ActiveEventLoop, key: Key, down: bool) {
        self.fly.set_key(key, down);
        if !down {
            return;
        }
        match controls::press(key, &mut self.tracer) {
            Action::None => {}
            Action::Options => {
                if let Err(e) = self.renderer.set_tracer_options(self.tracer.clone()) {
                    self.fail(el, e);
                }
            }
            Action::SaveCamera => {
                let json = serde_json::to_string_pretty(&self.fly.camera()).expect("a camera");
                println!("{json}");
                let n = self.saved.len();
                let p = self.opts.save_dir.join(format!("camera-{n:03}.json"));
                match crate::io::write_atomic(&p, json.as_bytes()) {
                    Ok(()) => self.saved.push(p),
                    Err(e) => self.fail(el, format!("{}: {e}", p.display())),
                }
            }
            Action::Screenshot => self.shot_pending = true,
            Action::Quit => el.exit(),
        }
    }

    fn frame(&mut self, el: &ActiveEventLoop) {
        let now = Instant::now();
        self.began.get_or_insert(now);
        while let Some(e) = self.opts.script.get(self.next_event) {
            if e.frame > self.frame {
                break;
            }
            let e = e.clone();
            self.next_event += 1;
            if let Some(k) = e.key {
                self.key(el, k, e.down);
            }
            if let Some([dx, dy]) = e.drag {
                self.fly.drag(dx, dy);
            }
            if let Some(n) = e.wheel {
                self.fly.wheel(n);
            }
        }
        let dt = match (self.opts.frames, self.last) {
            (Some(_), _) => FIXED_STEP,
            (None, Some(l)) => now.duration_since(l).as_secs_f64().min(0.1),
            (None, None) => 0.0,
        };
        self.last = Some(now);
        self.fly.advance(dt);
        // Where the tracer shares the window's device, the image stays there, but for a
        // screenshot's frame (read back for the PNG) and the blur's (made on the host).
        let on_device = self
            .presenter
            .as_ref()
            .is_some_and(|p| p.tracer_device().is_some())
            && !self.tracer.blur;
        let last = self.opts.frames.is_some_and(|n| self.frame + 1 >= n);
        let shot = self.shot_pending || (last && self.opts.screenshot.is_some());
        self.renderer.set_image_on_device(on_device && !shot);
        let (rendered, st) = match self.renderer.frame(&self.fly.camera(), None) {
            Ok(r) => r,
            Err(e) => return self.fail(el, e),
        };
        for w in self.renderer.take_warnings() {
            eprintln!("warning: {w}");
        }
        self.slices_loaded += st.slices_loaded;
        self.rays += rendered.frame.width as u64 * rendered.frame.height as u64;
        self.trace_seconds += rendered.kernel_seconds.unwrap_or(rendered.frame.seconds);
        let (w, h) = rendered.size();
        if let Some(b) = rendered.readback_bytes {
            self.readback_bytes += b;
            self.image_readbacks += !rendered.rgb.is_empty() as u32;
        }
        if let Some(p) = self.presenter.as_mut() {
            let r = match self.renderer.tracer().device_image() {
                Some((buffer, bw, bh)) if on_device => p.present_device(buffer, bw, bh),
                _ => {
                    self.host_uploads += 1;
                    p.present(&rendered.image(), w, h)
                }
            };
            if let Err(e) = r {
                return self.fail(el, e);
            }
        }
        self.frame += 1;
        if let Some(win) = &self.window {
            let s = self.renderer.streamer();
            let ms = now.elapsed().as_secs_f64() * 1e3;
            let mrays = (w as f64 * h as f64) / (ms * 1e-3) / 1e6;
            win.set_title(&format!(
                "esvo view: {ms:.1} ms, {mrays:.1} Mrays/s, {:.1} MiB resident, {} slices ({} loaded)",
                s.resident_bytes() as f64 / 1048576.0,
                s.resident_slices().len(),
                st.slices_loaded
            ));
        }
        if std::mem::take(&mut self.shot_pending) {
            let n = self.saved.len();
            let p = self.opts.save_dir.join(format!("screenshot-{n:03}.png"));
            self.save(el, &rendered, p, false);
        }
        if self.opts.frames.is_some_and(|n| self.frame >= n) {
            if let Some(p) = self.opts.screenshot.clone() {
                self.save(el, &rendered, p, true);
            }
            el.exit();
        }
    }

    fn save(&mut self, el: &ActiveEventLoop, r: &Rendered, p: PathBuf, last: bool) {
        match r.write(self.renderer.octree(), &p, None) {
            Ok(()) if last => self.shot = Some(p),
            Ok(()) => self.saved.push(p),
            Err(e) => self.fail(el, e),
        }
    }
}

impl ApplicationHandler for App {
    fn resumed(&mut self, el: &ActiveEventLoop) {
        if self.window.is_some() {
            return;
        }
        let attrs = Window::default_attributes()
            .with_title("esvo view")
            .with_inner_size(winit::dpi::PhysicalSize::new(self.width, self.height));
        let window = match el.create_window(attrs) {
            Ok(w) => Arc::new(w),
            Err(e) => return self.fail(el, format!("window: {e}")),
        };
        let tracing = self.share.then_some(self.tracer.device.as_deref());
        match present::Presenter::new(window.clone(), el.owned_display_handle(), tracing) {
            Ok(p) => self.presenter = Some(p),
            Err(e) => return self.fail(el, e),
        }
        // The wgpu tracer on the window's device.
        if let Some(d) = self.presenter.as_ref().and_then(|p| p.tracer_device()) {
            self.tracer.wgpu_device = Some(d.clone());
            if let Err(e) = self.renderer.replace_tracer(self.tracer.clone()) {
                return self.fail(el, e);
            }
        }
        window.request_redraw();
        self.window = Some(window);
    }

    fn window_event(&mut self, el: &ActiveEventLoop, _: WindowId, event: WindowEvent) {
        match event {
            WindowEvent::CloseRequested => el.exit(),
            WindowEvent::Resized(size) => {
                if let Some(p) = self.presenter.as_mut() {
                    p.resize(size.width, size.height);
                }
                // A run with a frame count keeps its frame size.
                if self.opts.frames.is_none() && size.width > 0 && size.height > 0 {
                    match self.renderer.set_size(size.width, size.height) {
                        Ok(()) => (self.width, self.height) = (size.width, size.height),
                        Err(e) => eprintln!("warning: {e}"),
                    }
                }
            }
            WindowEvent::KeyboardInput { event, .. } => {
                if let (PhysicalKey::Code(code), false) = (event.physical_key, event.repeat) {
                    if let Some(k) = key_of(code) {
                        self.key(el, k, event.state == ElementState::Pressed);
                    }
                }
            }
            WindowEvent::MouseInput {
                state,
                button: MouseButton::Left,
                ..
            } => {
                self.dragging = state == ElementState::Pressed;
            }
            WindowEvent::CursorMoved { position, .. } => {
                let p = (position.x, position.y);
                if let (true, Some(c)) = (self.dragging, self.cursor) {
                    self.fly.drag(p.0 - c.0, p.1 - c.1);
                }
                self.cursor = Some(p);
            }
            WindowEvent::MouseWheel { delta, .. } => self.fly.wheel(match delta {
                MouseScrollDelta::LineDelta(_, y) => f64::from(y),
                MouseScrollDelta::PixelDelta(p) => p.y / 40.0,
            }),
            WindowEvent::RedrawRequested => {
                self.frame(el);
                if let Some(w) = &self.window {
                    w.request_redraw();
                }
            }
            _ => {}
        }
    }
}

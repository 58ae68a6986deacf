//! A robot's control loop around lelan-infer: a camera thread delivers frames, the loop runs
//! the policy on the newest one at 10 Hz and sends the controller's command. For a policy with
//! a history encoder (`lelan_col`), `Policy::act_stream` keeps the last frames as the official
//! node does and passes the one 10 ticks old, and keeps that frame's token from the tick it
//! was current, so each tick encodes one frame.
//!
//! ```sh
//! cargo run --release -p lelan-infer --example control_loop -- POLICY.safetensors "go to the red chair"
//! ```
//! The camera here is simulated (a moving gradient); replace `grab_frame` and `send` with the
//! robot's own I/O.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use burn::tensor::Device;
use lelan_infer::{Controller, ControllerConfig, ImageRef, LoadOptions, PixelLayout, Policy};

/// A BGR frame as an OpenCV camera would give it, and when it was taken.
struct Frame {
    bgr: Vec<u8>,
    width: usize,
    height: usize,
    taken: Instant,
}

fn grab_frame(t: usize) -> Frame {
    let (width, height) = (320, 240);
    let mut bgr = Vec::with_capacity(width * height * 3);
    for y in 0..height {
        for x in 0..width {
            bgr.extend_from_slice(&[((x + t) % 256) as u8, (y % 256) as u8, 128]);
        }
    }
    Frame {
        bgr,
        width,
        height,
        taken: Instant::now(),
    }
}

fn send(v_mps: f64, w_radps: f64) {
    println!("cmd_vel: linear.x = {v_mps:+.3} m/s, angular.z = {w_radps:+.3} rad/s");
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let (Some(weights), Some(prompt)) = (args.next(), args.next()) else {
        eprintln!("usage: control_loop POLICY_FILE PROMPT");
        std::process::exit(2);
    };
    let device = Device::flex();
    // On a CPU device the prepared path is the default: same outputs, 1.5–1.9× faster.
    let policy = Policy::load(weights.as_ref(), &LoadOptions::default(), &device)?;
    let mut controller = Controller::new(ControllerConfig::default());

    // The camera runs on its own thread and keeps only the newest frame.
    let latest: Arc<Mutex<Option<Frame>>> = Arc::new(Mutex::new(None));
    let camera = Arc::clone(&latest);
    std::thread::spawn(move || {
        for t in 0.. {
            if let Ok(mut slot) = camera.lock() {
                *slot = Some(grab_frame(t));
            }
            std::thread::sleep(Duration::from_millis(33));
        }
    });

    let start = Instant::now();
    let period = Duration::from_secs_f64(controller.period_s());
    for _ in 0..30 {
        let tick = Instant::now();
        let frame = latest.lock().ok().and_then(|mut f| f.take());
        let prediction = match &frame {
            Some(f) => {
                let image = ImageRef::new(&f.bgr, f.width, f.height, PixelLayout::Bgr8)?;
                // A history policy (`lelan_col`) keeps the frame of HISTORY_TICKS calls
                // before itself (the first frame until there is one, as the official node).
                let action = policy.act_stream(image, &prompt)?;
                Some(action.prediction(f.taken.duration_since(start).as_secs_f64()))
            }
            None => None,
        };
        let command = controller.tick(start.elapsed().as_secs_f64(), prediction.as_ref());
        send(command.v_mps, command.w_radps);
        if let Some(reason) = command.stop {
            println!("  stopped: {reason:?}");
        }
        std::thread::sleep(period.saturating_sub(tick.elapsed()));
    }
    Ok(())
}

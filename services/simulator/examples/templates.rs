//! Writes the target's templates of a scenario as one PNG strip (for a look).
use cel_simulator::{image, Scenario, Simulation};
fn main() {
    let path = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "scenarios/test-1.toml".into());
    let out = std::env::args()
        .nth(2)
        .unwrap_or_else(|| "/tmp/templates.png".into());
    let s = Scenario::load(std::path::Path::new(&path), &[]).expect("scenario");
    let mut sim = Simulation::new(&s, 1);
    let mut t = <shared_types::Templates as shared_types::Message>::boxed_zeroed();
    sim.templates(&mut t, 48);
    let n = t.count as usize;
    let (w, h) = (t.images[0].width as usize, t.images[0].height as usize);
    let mut strip = vec![0u8; w * h * 3 * n];
    for k in 0..n {
        for y in 0..h {
            for x in 0..w {
                let src = (y * w + x) * 3;
                let dst = (y * w * n + k * w + x) * 3;
                strip[dst..dst + 3].copy_from_slice(&t.images[k].pixels[src..src + 3]);
            }
        }
    }
    image::write_png(std::path::Path::new(&out), (w * n) as u32, h as u32, &strip).expect("png");
}

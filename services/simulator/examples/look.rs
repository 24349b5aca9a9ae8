use cel_simulator::render::Renderer;
use cel_simulator::{image, Scenario, Simulation};
fn main() {
    let s = Scenario::parse(
        "x",
        "[occlusion]\nratio = 0.5\n[distractors]\ncount = 5\nnear_route = 3\n",
        &[],
    )
    .unwrap();
    let mut sim = Simulation::new(&s, 3);
    let mut buf = vec![0u8; 480 * 480 * 3];
    let t = std::time::Instant::now();
    for _ in 0..50 {
        sim.render(&mut buf, 480 * 3);
    }
    println!("render {:?}", t.elapsed() / 50);
    let mut r = Renderer::new();
    let t = std::time::Instant::now();
    for _ in 0..50 {
        r.render(
            &sim.world.ground,
            &[],
            sim.world.sun,
            &sim.uav,
            &sim.camera,
            480,
            480,
            1440,
            &mut buf,
        );
    }
    println!("ground only {:?}", t.elapsed() / 50);
    sim.render(&mut buf, 480 * 3);
    image::write_png(std::path::Path::new("/tmp/frame0.png"), 480, 480, &buf).unwrap();
    println!("truth {:?}", sim.truth());
}

use dreamfly_sim::{city::*, render::*};
use dreamfly_proto::Pose;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let style: Style = args[1].parse().unwrap();
    let c = City::generate(CitySpec::new(5, style));
    let z: f64 = args[2].parse().unwrap();
    let pitch: f64 = args[3].parse().unwrap();
    let cam = Camera::new(Pose::new(-c.half_extent*0.6, -c.half_extent*0.3 + 8.0 - c.block_pitch/2.0 , z, 0.4), pitch, 512, 512);
    let f = render(&c, &cam);
    image::save_buffer(&args[4], &f.rgb, 512, 512, image::ExtendedColorType::Rgb8).unwrap();
    let t = std::time::Instant::now();
    let cam = Camera { width: 128, height: 128, ..cam };
    let mut fr = Frame::default();
    for _ in 0..200 { render_into(&c, &cam, &mut fr); }
    println!("{} fps", 200.0 / t.elapsed().as_secs_f64());
}

//! Converts any PLY the reader understands into a compact binary PLY:
//! `cargo run -p dpvl-data --example convert_ply -- IN.ply OUT.ply`.
//! (This is how `assets/models/obj_000001.ply` was made from BOP's ASCII model.)

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 3 {
        eprintln!("usage: convert_ply IN.ply OUT.ply");
        std::process::exit(2);
    }
    let result = dpvl_data::Mesh::read_ply(args[1].as_ref()).and_then(|m| {
        m.write_ply(args[2].as_ref())?;
        Ok(m)
    });
    match result {
        Ok(m) => println!(
            "{}: {} vertices, {} triangles",
            args[2],
            m.vertices.len(),
            m.faces.len()
        ),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}

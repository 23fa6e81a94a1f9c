//! PNG plots of `tandem-calibrate` (`evaluate --plot`, and `plot-evaluation` for a
//! `tandemctl --json evaluate` report): the error histogram of the paper's Fig. 7. Text needs a
//! TTF font, loaded at run time from /usr/share/fonts; without one the plots have no labels.

use std::path::Path;

use plotters::prelude::*;

use tandem_proto::evaluate::Outcome;

/// Whether text can be drawn.
#[derive(Debug, Clone, Copy)]
pub struct Fonts {
    pub ok: bool,
}

/// What to tell a person whose machine has no font for the labels.
pub const NO_FONT_HINT: &str =
    "no DejaVuSans.ttf under /usr/share/fonts (apt-get install fonts-dejavu-core): plots without labels";

/// Load DejaVu Sans as plotters' "sans-serif", once per process.
pub fn fonts() -> Fonts {
    static LOADED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *LOADED.get_or_init(|| {
        const CANDIDATES: [&str; 3] = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
        ];
        CANDIDATES.iter().any(|p| match std::fs::read(p) {
            Ok(bytes) => {
                // plotters wants 'static bytes; this runs once per process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            }
            Err(_) => false,
        })
    });
    Fonts { ok }
}

fn e<E: std::fmt::Debug>(x: E) -> String {
    format!("plot: {x:?}")
}

/// Histograms of the errors side by side, one panel per set, 41 bins over [-range, range] deg.
pub fn histograms(path: &Path, sets: &[(&str, &[Outcome])], range_deg: f64, f: &Fonts) -> Result<(), String> {
    let root = BitMapBackend::new(path, (600 * sets.len().max(1) as u32, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(e)?;
    let panels = root.split_evenly((1, sets.len().max(1)));
    let bins = 41usize;
    let w = 2.0 * range_deg / bins as f64;
    for (area, (name, o)) in panels.iter().zip(sets) {
        let mut count = vec![0u32; bins];
        for x in o.iter() {
            let k = ((x.error_rad.to_degrees() + range_deg) / w).floor();
            if k >= 0.0 && (k as usize) < bins {
                count[k as usize] += 1;
            }
        }
        let top = count.iter().copied().max().unwrap_or(1).max(1);
        let mut b = ChartBuilder::on(area);
        b.margin(15);
        if f.ok {
            b.caption(*name, ("sans-serif", 20)).x_label_area_size(45).y_label_area_size(60);
        }
        let mut c = b.build_cartesian_2d(-range_deg..range_deg, 0u32..(top + top / 10 + 1)).map_err(e)?;
        let mut mesh = c.configure_mesh();
        if f.ok {
            mesh.x_desc("error (deg)").y_desc("count").x_labels(5).label_style(("sans-serif", 14));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(e)?;
        c.draw_series(count.iter().enumerate().map(|(k, n)| {
            let x0 = -range_deg + w * k as f64;
            Rectangle::new([(x0, 0), (x0 + w * 0.9, *n)], BLUE.mix(0.6).filled())
        }))
        .map_err(e)?;
    }
    root.present().map_err(e)?;
    Ok(())
}

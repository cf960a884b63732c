//! Criterion as every obsloop bench configures it. obsloop enables plotters' `ab_glyph` text
//! backend (its figures carry their own font), and cargo unifies that feature into the plotters
//! criterion draws its reports with; `ab_glyph` knows no font until one is registered, so without
//! this the first report panics with `FontUnavailable`.

use plotters::style::FontStyle;

/// DejaVu Sans, the font obsloop's figures bundle (license in `assets/fonts/`).
const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Criterion's defaults, with the bundled font registered for its plots.
pub fn criterion() -> criterion::Criterion {
    for style in [FontStyle::Normal, FontStyle::Bold] {
        plotters::style::register_font("sans-serif", style, FONT)
            .unwrap_or_else(|_| panic!("assets/fonts/DejaVuSans.ttf does not parse"));
    }
    criterion::Criterion::default()
}

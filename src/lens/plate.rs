//! The chessboard plate for `lens fit`, printable at true scale: `cols` × `rows` squares of
//! `square_mm` (the top-left square black) inside a white margin one square wide, the values that
//! go into `targets.csv`, and a 50 mm ruler to check the printer's scale.
//!
//! A plate's scale error is the lens fit's scale error: a plate printed 0.5 % large makes every
//! µm/px 0.5 % large, and every size the station measures with it (10.215 mm read as 10.266 mm).
//! Paper is for trying the procedure; production uses a glass or metal plate with a certified
//! pitch, whose square size goes into `targets.csv`.

/// What a plate is: squares across, squares down, and the side of one square.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlateSpec {
    pub cols: usize,
    pub rows: usize,
    pub square_mm: f64,
}

/// The printed ruler's length.
pub const RULER_MM: f64 = 50.0;

/// One filled rectangle of the drawing, mm from the page's top-left corner.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    pub x_mm: f64,
    pub y_mm: f64,
    pub w_mm: f64,
    pub h_mm: f64,
}

/// The page: its size, the black rectangles (squares, the ruler and its ticks) and the lines of
/// text with their baselines, all in mm.
#[derive(Clone, Debug, PartialEq)]
pub struct PlatePage {
    pub width_mm: f64,
    pub height_mm: f64,
    pub black: Vec<Rect>,
    pub text: Vec<(f64, f64, String)>,
}

impl PlateSpec {
    /// Inner corners along each axis: what `findChessboardCorners` looks for.
    pub fn inner_corners(&self) -> (usize, usize) {
        (self.cols.saturating_sub(1), self.rows.saturating_sub(1))
    }

    /// The `targets.csv` line of an image of this plate.
    pub fn targets_line(&self, file: &str) -> String {
        format!("{file},{},{},{}", self.cols, self.rows, self.square_mm)
    }

    /// The page laid out: a 10 mm page margin, the plate with its white margin of one square, then
    /// the ruler (1 mm ticks, longer every 5 and 10 mm) and the text below it.
    pub fn page(&self) -> PlatePage {
        let s = self.square_mm;
        let margin = 10.0;
        let (plate_w, plate_h) = ((self.cols + 2) as f64 * s, (self.rows + 2) as f64 * s);
        let mut black = Vec::new();
        for r in 0..self.rows {
            for c in 0..self.cols {
                if (r + c) % 2 == 0 {
                    black.push(Rect {
                        x_mm: margin + (c + 1) as f64 * s,
                        y_mm: margin + (r + 1) as f64 * s,
                        w_mm: s,
                        h_mm: s,
                    });
                }
            }
        }
        let ruler_y = margin + plate_h + 8.0;
        black.push(Rect { x_mm: margin, y_mm: ruler_y, w_mm: RULER_MM, h_mm: 0.3 });
        for k in 0..=RULER_MM as usize {
            let len = if k % 10 == 0 {
                4.0
            } else if k % 5 == 0 {
                3.0
            } else {
                2.0
            };
            black.push(Rect { x_mm: margin + k as f64 - 0.1, y_mm: ruler_y - len, w_mm: 0.2, h_mm: len });
        }
        let t = ruler_y + 7.0;
        let text = vec![
            (margin, t, format!("{RULER_MM} mm: measure this ruler; a print off by more than 0.1 mm is off by 0.2 %")),
            (
                margin,
                t + 5.0,
                format!(
                    "plate {} x {} squares of {} mm ({} x {} inner corners); targets.csv: FILE,{},{},{}",
                    self.cols,
                    self.rows,
                    s,
                    self.cols.saturating_sub(1),
                    self.rows.saturating_sub(1),
                    self.cols,
                    self.rows,
                    s
                ),
            ),
            (
                margin,
                t + 10.0,
                "print at 100 % (no fit to page); paper for trying, glass or metal for production".into(),
            ),
        ];
        PlatePage {
            width_mm: (margin * 2.0 + plate_w).max(margin * 2.0 + RULER_MM + 120.0),
            height_mm: t + 10.0 + margin,
            black,
            text,
        }
    }
}

fn num(v: f64) -> String {
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s.is_empty() || s == "-" {
        "0".into()
    } else {
        s.to_string()
    }
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

impl PlatePage {
    /// SVG in mm: the page's width and height carry the unit, and the view box is in mm, so a
    /// printer at 100 % draws each square at its size.
    pub fn svg(&self) -> String {
        let mut out = format!(
            "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<svg xmlns=\"http://www.w3.org/2000/svg\" \
             width=\"{w}mm\" height=\"{h}mm\" viewBox=\"0 0 {w} {h}\">\n<rect x=\"0\" y=\"0\" width=\"{w}\" \
             height=\"{h}\" fill=\"#ffffff\"/>\n",
            w = num(self.width_mm),
            h = num(self.height_mm)
        );
        for r in &self.black {
            out.push_str(&format!(
                "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"#000000\"/>\n",
                num(r.x_mm),
                num(r.y_mm),
                num(r.w_mm),
                num(r.h_mm)
            ));
        }
        for (x, y, t) in &self.text {
            out.push_str(&format!(
                "<text x=\"{}\" y=\"{}\" font-family=\"sans-serif\" font-size=\"3\">{}</text>\n",
                num(*x),
                num(*y),
                xml_escape(t)
            ));
        }
        out.push_str("</svg>\n");
        out
    }

    /// A one-page PDF (1.4) of the same drawing: points of 1/72 inch, y upwards, Helvetica.
    pub fn pdf(&self) -> Vec<u8> {
        let pt = |mm: f64| mm * 72.0 / 25.4;
        let (w, h) = (pt(self.width_mm), pt(self.height_mm));
        let mut content = String::from("0 g\n");
        for r in &self.black {
            content.push_str(&format!(
                "{} {} {} {} re f\n",
                num(pt(r.x_mm)),
                num(h - pt(r.y_mm + r.h_mm)),
                num(pt(r.w_mm)),
                num(pt(r.h_mm))
            ));
        }
        for (x, y, t) in &self.text {
            let esc = t.replace('\\', "\\\\").replace('(', "\\(").replace(')', "\\)");
            let ascii: String = esc.chars().map(|c| if c.is_ascii() { c } else { '?' }).collect();
            content.push_str(&format!("BT /F1 8.5 Tf {} {} Td ({ascii}) Tj ET\n", num(pt(*x)), num(h - pt(*y))));
        }
        let objects = [
            "<< /Type /Catalog /Pages 2 0 R >>".to_string(),
            "<< /Type /Pages /Kids [3 0 R] /Count 1 >>".to_string(),
            format!(
                "<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {} {}] /Contents 4 0 R /Resources << /Font << /F1 5 0 R >> >> >>",
                num(w),
                num(h)
            ),
            format!("<< /Length {} >>\nstream\n{content}endstream", content.len()),
            "<< /Type /Font /Subtype /Type1 /BaseFont /Helvetica >>".to_string(),
        ];
        let mut out = b"%PDF-1.4\n".to_vec();
        let mut offsets = Vec::new();
        for (i, o) in objects.iter().enumerate() {
            offsets.push(out.len());
            out.extend_from_slice(format!("{} 0 obj\n{o}\nendobj\n", i + 1).as_bytes());
        }
        let xref = out.len();
        out.extend_from_slice(format!("xref\n0 {}\n0000000000 65535 f \n", objects.len() + 1).as_bytes());
        for o in offsets {
            out.extend_from_slice(format!("{o:010} 00000 n \n").as_bytes());
        }
        out.extend_from_slice(
            format!("trailer\n<< /Size {} /Root 1 0 R >>\nstartxref\n{xref}\n%%EOF\n", objects.len() + 1).as_bytes(),
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The numbers of every `name="…"` attribute of the SVG's black rectangles.
    fn black_rects(svg: &str) -> Vec<[f64; 4]> {
        svg.lines()
            .filter(|l| l.starts_with("<rect") && l.contains("#000000"))
            .map(|l| {
                let get = |name: &str| -> f64 {
                    let rest = l.split_once(&format!(" {name}=\"")).unwrap().1;
                    rest.split('"').next().unwrap().parse().unwrap()
                };
                [get("x"), get("y"), get("width"), get("height")]
            })
            .collect()
    }

    #[test]
    fn the_svg_is_at_true_scale_and_its_squares_measure_their_stated_size() {
        let spec = PlateSpec { cols: 13, rows: 9, square_mm: 2.5 };
        let svg = spec.page().svg();
        // The page is in mm, its view box in the same numbers: one user unit is one mm.
        let width = svg.split_once("width=\"").unwrap().1.split('"').next().unwrap().to_string();
        let view = svg.split_once("viewBox=\"0 0 ").unwrap().1.split(' ').next().unwrap().to_string();
        assert_eq!(width, format!("{view}mm"));
        let rects = black_rects(&svg);
        let squares: Vec<&[f64; 4]> = rects.iter().filter(|r| r[2] == r[3] && r[2] > 1.0).collect();
        // 13 × 9 squares, black on even (row + column): 59 of them, each 2.5 mm.
        assert_eq!(squares.len(), 59);
        assert!(squares.iter().all(|r| r[2] == 2.5 && r[3] == 2.5));
        // The top-left square is black and one square in from the plate's white margin (10 mm page margin).
        assert!(squares.iter().any(|r| r[0] == 12.5 && r[1] == 12.5));
        // Neighbours along a row are two squares apart (5 mm).
        assert!(squares.iter().any(|r| r[0] == 17.5 && r[1] == 12.5));
        // The ruler: 50 mm long, 51 ticks.
        assert!(rects.iter().any(|r| r[2] == 50.0));
        assert_eq!(rects.iter().filter(|r| r[2] == 0.2).count(), 51);
        assert!(svg.contains("targets.csv: FILE,13,9,2.5"), "{svg}");
        assert_eq!(spec.targets_line("plate-01.png"), "plate-01.png,13,9,2.5");
        assert_eq!(spec.inner_corners(), (12, 8));
    }

    #[test]
    fn the_pdf_has_one_page_at_the_same_scale() {
        let spec = PlateSpec { cols: 11, rows: 8, square_mm: 5.0 };
        let page = spec.page();
        let pdf = page.pdf();
        let text = String::from_utf8_lossy(&pdf);
        assert!(text.starts_with("%PDF-1.4\n") && text.trim_end().ends_with("%%EOF"));
        // A 5 mm square is 14.1732 pt.
        assert!(text.contains(" 14.1732 14.1732 re f"), "{text}");
        // The cross-reference table points at each object.
        let xref: usize = text.rsplit_once("startxref\n").unwrap().1.lines().next().unwrap().parse().unwrap();
        assert!(text[xref..].starts_with("xref\n0 6\n"));
        for k in 1..=5 {
            let at = text.find(&format!("{k} 0 obj")).unwrap();
            assert!(text.contains(&format!("{at:010} 00000 n")), "object {k}");
        }
    }
}

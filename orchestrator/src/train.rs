//! `cel train`: the whole multi-process pipeline in lockstep with the policy stage in train
//! mode, and the training curve as a picture.

use std::fmt::Write;

/// One row of the policy's training.csv.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurvePoint {
    pub episode: f64,
    pub reward: f64,
    pub average: f64,
}

/// Reads the (episode, episode_reward, avg_reward_1000) columns of training.csv.
pub fn read_curve(csv: &str) -> Vec<CurvePoint> {
    let mut lines = csv.lines();
    let Some(header) = lines.next() else {
        return Vec::new();
    };
    let cols: Vec<&str> = header.split(',').collect();
    let find = |name: &str| cols.iter().position(|c| *c == name);
    let (Some(e), Some(r), Some(a)) = (
        find("episode"),
        find("episode_reward"),
        find("avg_reward_1000"),
    ) else {
        return Vec::new();
    };
    lines
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some(CurvePoint {
                episode: f.get(e)?.parse().ok()?,
                reward: f.get(r)?.parse().ok()?,
                average: f.get(a)?.parse().ok()?,
            })
        })
        .collect()
}

/// The training curve as an SVG line chart: episode reward (thin) and the average over the
/// last 1000 episodes (thick), as the paper plots it (Fig. 4).
pub fn curve_svg(points: &[CurvePoint], title: &str) -> String {
    let (w, h, ml, mr, mt, mb) = (800.0, 420.0, 70.0, 20.0, 40.0, 50.0);
    let mut svg = String::new();
    let _ = write!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = write!(svg, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    let _ = write!(
        svg,
        r#"<text x="{}" y="24" font-size="15" text-anchor="middle">{}</text>"#,
        w / 2.0,
        xml(title)
    );
    if points.is_empty() {
        let _ = write!(
            svg,
            r#"<text x="{}" y="{}" text-anchor="middle">no finished episode yet</text></svg>"#,
            w / 2.0,
            h / 2.0
        );
        return svg;
    }
    let x0 = points.first().map(|p| p.episode).unwrap_or(0.0);
    let x1 = points
        .last()
        .map(|p| p.episode)
        .unwrap_or(1.0)
        .max(x0 + 1.0);
    let ymin = points
        .iter()
        .map(|p| p.reward.min(p.average))
        .fold(f64::MAX, f64::min);
    let ymax = points
        .iter()
        .map(|p| p.reward.max(p.average))
        .fold(f64::MIN, f64::max);
    let (ymin, ymax) = if ymax - ymin < 1e-9 {
        (ymin - 1.0, ymax + 1.0)
    } else {
        (ymin, ymax)
    };
    let sx = |x: f64| ml + (x - x0) / (x1 - x0) * (w - ml - mr);
    let sy = |y: f64| mt + (ymax - y) / (ymax - ymin) * (h - mt - mb);
    let _ = write!(
        svg,
        r#"<line x1="{ml}" y1="{}" x2="{}" y2="{}" stroke="black"/>"#,
        h - mb,
        w - mr,
        h - mb
    );
    let _ = write!(
        svg,
        r#"<line x1="{ml}" y1="{mt}" x2="{ml}" y2="{}" stroke="black"/>"#,
        h - mb
    );
    for k in 0..=5 {
        let yv = ymin + (ymax - ymin) * k as f64 / 5.0;
        let xv = x0 + (x1 - x0) * k as f64 / 5.0;
        let _ = write!(
            svg,
            r#"<text x="{}" y="{}" text-anchor="end">{yv:.1}</text>"#,
            ml - 6.0,
            sy(yv) + 4.0
        );
        let _ = write!(
            svg,
            r##"<line x1="{ml}" y1="{}" x2="{}" y2="{}" stroke="#ddd"/>"##,
            sy(yv),
            w - mr,
            sy(yv)
        );
        let _ = write!(
            svg,
            r#"<text x="{}" y="{}" text-anchor="middle">{xv:.0}</text>"#,
            sx(xv),
            h - mb + 18.0
        );
    }
    let _ = write!(
        svg,
        r#"<text x="{}" y="{}" text-anchor="middle">episode</text>"#,
        (ml + w - mr) / 2.0,
        h - 10.0
    );
    let _ = write!(
        svg,
        r#"<text x="16" y="{}" transform="rotate(-90 16 {})" text-anchor="middle">episode reward</text>"#,
        (mt + h - mb) / 2.0,
        (mt + h - mb) / 2.0
    );
    let poly = |f: &dyn Fn(&CurvePoint) -> f64| {
        points
            .iter()
            .map(|p| format!("{:.1},{:.1}", sx(p.episode), sy(f(p))))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let _ = write!(
        svg,
        r##"<polyline fill="none" stroke="#9bb8d8" stroke-width="1" points="{}"/>"##,
        poly(&|p| p.reward)
    );
    let _ = write!(
        svg,
        r##"<polyline fill="none" stroke="#1f4e8c" stroke-width="2.5" points="{}"/>"##,
        poly(&|p| p.average)
    );
    let _ = write!(
        svg,
        r##"<text x="{}" y="{}" fill="#9bb8d8">episode reward</text>"##,
        w - mr - 230.0,
        mt + 14.0
    );
    let _ = write!(
        svg,
        r##"<text x="{}" y="{}" fill="#1f4e8c">average of the last 1000 episodes</text>"##,
        w - mr - 230.0,
        mt + 30.0
    );
    svg.push_str("</svg>");
    svg
}

fn xml(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_curve_is_read_from_the_policys_csv() {
        let csv = "episode,steps,episode_reward,avg_reward_1000,epsilon\n0,10,1.5,1.5,0.9\n1,12,2.5,2.0,0.8\nbad line\n";
        let c = read_curve(csv);
        assert_eq!(c.len(), 2);
        assert_eq!(
            c[1],
            CurvePoint {
                episode: 1.0,
                reward: 2.5,
                average: 2.0
            }
        );
        let svg = curve_svg(&c, "CEL(Rules) <test>");
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>") && svg.contains("&lt;test&gt;"));
        assert_eq!(svg.matches("<polyline").count(), 2);
    }
}

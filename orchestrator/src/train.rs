//! `cel train`: the whole multi-process pipeline in lockstep with the policy stage in train
//! mode, and the training curve as a picture.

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

/// The training curve as a chart: episode reward (thin) and the average over the last 1000
/// episodes (thick), as the paper plots it (Fig. 4).
pub fn curve_chart(points: &[CurvePoint], title: &str) -> crate::plot::Chart {
    let line = |label: &str, colour, stroke, f: &dyn Fn(&CurvePoint) -> f64| crate::plot::Series {
        label: label.into(),
        points: points.iter().map(|p| (p.episode, f(p), None)).collect(),
        colour,
        stroke,
        marks: false,
    };
    crate::plot::Chart {
        title: title.into(),
        x_label: "episode".into(),
        y_label: "episode reward".into(),
        series: vec![
            line("episode reward", (155, 184, 216), 1, &|p| p.reward),
            line(
                "average of the last 1000 episodes",
                (31, 78, 140),
                3,
                &|p| p.average,
            ),
        ],
        y_range: None,
    }
}

/// The training curve as SVG (`cel train`'s training.svg).
pub fn curve_svg(points: &[CurvePoint], title: &str) -> Result<String, String> {
    crate::plot::svg(&curve_chart(points, title))
}

/// Several agents' training curves in one chart, as the paper's Fig. 4: the average episode
/// reward over the last 1000 episodes against episodes, a line per agent.
pub fn curves_chart(curves: &[(String, Vec<CurvePoint>)]) -> crate::plot::Chart {
    crate::plot::Chart {
        title: "Training: average episode reward over the last 1000 episodes".into(),
        x_label: "episode".into(),
        y_label: "average episode reward".into(),
        series: curves
            .iter()
            .enumerate()
            .map(|(i, (label, points))| crate::plot::Series {
                label: label.clone(),
                points: points
                    .iter()
                    .map(|p| (p.episode, p.average, None))
                    .collect(),
                colour: crate::plot::PALETTE[i % crate::plot::PALETTE.len()],
                stroke: 2,
                marks: false,
            })
            .collect(),
        y_range: None,
    }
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
        let svg = curve_svg(&c, "CEL(Rules) <test>").expect("svg");
        assert!(svg.starts_with("<svg") && svg.contains("&lt;test&gt;"));
        assert!(svg.contains("average of the last 1000 episodes"));
        let chart = curve_chart(&c, "t");
        assert_eq!(chart.series.len(), 2);
        assert_eq!(
            chart.series[1].points,
            vec![(0.0, 1.5, None), (1.0, 2.0, None)]
        );
        let both = curves_chart(&[("CEL(Rules)".into(), c.clone()), ("EL(EA)".into(), c)]);
        assert_eq!(both.series.len(), 2);
        assert_eq!(both.series[1].label, "EL(EA)");
    }
}

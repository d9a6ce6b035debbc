//! A run's loss history as a reader takes it: CSV, and the paper's loss figure.

use super::{StepLosses, Trainer};

impl Trainer {
    /// The losses as CSV (`epoch,step,g_loss,d_loss,l1,mse,adv,det,det_head,seam,edge`).
    pub fn history_csv(&self) -> String {
        let mut s = String::from("epoch,step,g_loss,d_loss,l1,mse,adv,det,det_head,seam,edge\n");
        for h in &self.history {
            s.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{},{}\n",
                h.epoch, h.step, h.g, h.d, h.l1, h.mse, h.adv, h.det, h.det_head, h.seam, h.edge
            ));
        }
        s
    }

    /// The paper's loss figure: generator and discriminator loss per step (smoothed).
    pub fn loss_figure(&self) -> crate::plot::Figure<'static> {
        use crate::plot::{Chart, Figure, Series};
        let smooth = |f: fn(&StepLosses) -> f32| -> Vec<(f64, f64)> {
            let k = (self.history.len() / 100).max(1);
            self.history
                .chunks(k)
                .map(|c| {
                    (
                        c[c.len() - 1].step as f64,
                        c.iter().map(|h| f(h) as f64).sum::<f64>() / c.len() as f64,
                    )
                })
                .collect()
        };
        let chart = Chart {
            title: "GAN training losses",
            x_label: "step",
            y_label: "loss (smoothed)",
            series: vec![
                Series {
                    label: "generator",
                    color: image::Rgb([220, 50, 47]),
                    points: smooth(|h| h.g),
                },
                Series {
                    label: "discriminator",
                    color: image::Rgb([38, 139, 210]),
                    points: smooth(|h| h.d),
                },
            ],
            equal_axes: false,
        };
        Figure::single(chart, (900, 420))
    }
}

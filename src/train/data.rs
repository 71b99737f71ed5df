//! A training collection with image-level labels only: `places/<place>/*.jpg` (one label per
//! folder) and, optionally, `sf-streets/*.jpg` with `gps.tsv` (image, lat, lon), where photos
//! near each other may show the same street. The split holds out whole places, and a band of
//! the GPS photos with a gap between it and the training ones.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// Where a photo was taken, as far as the labels say.
#[derive(Clone, Debug, PartialEq)]
pub enum Label {
    Place(String),
    Gps { lat: f64, lon: f64 },
}

#[derive(Clone, Debug)]
pub struct Photo {
    pub path: PathBuf,
    pub label: Label,
}

/// GPS photos this close may show the same scene (positive candidates).
pub const GPS_NEAR_M: f64 = 40.0;
/// GPS photos this far apart are different places (negatives).
pub const GPS_FAR_M: f64 = 400.0;
/// Held-out GPS photos are at least this far from every training one.
pub const GPS_GAP_M: f64 = 150.0;

pub fn distance_m(a: (f64, f64), b: (f64, f64)) -> f64 {
    let r = 6_371_000.0;
    let (la, lb) = (a.0.to_radians(), b.0.to_radians());
    let dlat = lb - la;
    let dlon = (b.1 - a.1).to_radians();
    let h = (dlat / 2.0).sin().powi(2) + la.cos() * lb.cos() * (dlon / 2.0).sin().powi(2);
    2.0 * r * h.sqrt().asin()
}

impl Photo {
    /// Labels say these two could show the same scene (to be verified by matching).
    pub fn may_overlap(&self, other: &Photo) -> bool {
        match (&self.label, &other.label) {
            (Label::Place(a), Label::Place(b)) => a == b,
            (Label::Gps { lat, lon }, Label::Gps { lat: la, lon: lo }) => {
                distance_m((*lat, *lon), (*la, *lo)) <= GPS_NEAR_M
            }
            _ => false,
        }
    }

    /// Labels say these two are different places.
    pub fn is_other_place(&self, other: &Photo) -> bool {
        match (&self.label, &other.label) {
            (Label::Place(a), Label::Place(b)) => a != b,
            (Label::Gps { lat, lon }, Label::Gps { lat: la, lon: lo }) => {
                distance_m((*lat, *lon), (*la, *lo)) >= GPS_FAR_M
            }
            _ => true,
        }
    }

    /// A coarse group for spreading negatives: the place, or a 400 m GPS cell.
    pub fn group(&self) -> String {
        match &self.label {
            Label::Place(p) => p.clone(),
            Label::Gps { lat, lon } => {
                let cell = GPS_FAR_M / 111_000.0;
                format!("gps {} {}", (lat / cell).floor(), (lon / cell).floor())
            }
        }
    }
}

/// Every photo of a collection, places first (sorted), then GPS photos.
pub fn scan(root: &Path) -> Result<Vec<Photo>> {
    let io = |p: &Path, e: std::io::Error| Error::io(p, e);
    let mut photos = Vec::new();
    let places = root.join("places");
    if places.is_dir() {
        let mut dirs: Vec<_> =
            std::fs::read_dir(&places).map_err(|e| io(&places, e))?.filter_map(|e| e.ok()).map(|e| e.path()).collect();
        dirs.sort();
        for dir in dirs.into_iter().filter(|d| d.is_dir()) {
            let place = dir.file_name().unwrap_or_default().to_string_lossy().to_string();
            for path in images_in(&dir)? {
                photos.push(Photo { path, label: Label::Place(place.clone()) });
            }
        }
    }
    for gps in [root.join("sf-streets/gps.tsv")].into_iter().filter(|p| p.exists()) {
        let dir = gps.parent().expect("a file has a folder").to_path_buf();
        let text = std::fs::read_to_string(&gps).map_err(|e| io(&gps, e))?;
        for (n, line) in text.lines().enumerate().skip(1) {
            let f: Vec<&str> = line.split('\t').collect();
            let parsed = match f.as_slice() {
                [name, lat, lon] => lat.parse().ok().zip(lon.parse().ok()).map(|(lat, lon)| (name, lat, lon)),
                _ => None,
            };
            let (name, lat, lon) = parsed.ok_or_else(|| {
                Error::InvalidArgument(format!("{}:{}: expected `image<TAB>lat<TAB>lon`", gps.display(), n + 1))
            })?;
            photos.push(Photo { path: dir.join(name), label: Label::Gps { lat, lon } });
        }
    }
    if photos.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: no photos (expected places/<place>/*.jpg or sf-streets/gps.tsv)",
            root.display()
        )));
    }
    Ok(photos)
}

fn images_in(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            let ext = p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
            ["jpg", "jpeg", "png", "webp"].contains(&ext.as_str())
        })
        .collect();
    out.sort();
    Ok(out)
}

/// Which photos train and which validate.
#[derive(Clone, Debug)]
pub struct Split {
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    pub val_places: Vec<String>,
}

/// Holds out `val_places` (or, if none are named, places drawn with `seed` until they hold
/// `val_share` of the place photos) and the southernmost `val_share` of the GPS photos, leaving
/// out of training those within [`GPS_GAP_M`] of any held-out one.
pub fn split(photos: &[Photo], val_places: &[String], val_share: f64, seed: u64) -> Split {
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for p in photos {
        if let Label::Place(name) = &p.label {
            *counts.entry(name.as_str()).or_default() += 1;
        }
    }
    let held: Vec<String> = if val_places.is_empty() {
        let mut names: Vec<&str> = counts.keys().copied().collect();
        super::shuffle(&mut names, seed);
        let total: usize = counts.values().sum();
        let mut taken = 0;
        let mut held = Vec::new();
        for name in names {
            if (taken as f64) >= val_share * total as f64 {
                break;
            }
            taken += counts[name];
            held.push(name.to_string());
        }
        held
    } else {
        val_places.to_vec()
    };
    let mut lats: Vec<f64> = photos
        .iter()
        .filter_map(|p| match p.label {
            Label::Gps { lat, .. } => Some(lat),
            _ => None,
        })
        .collect();
    lats.sort_by(f64::total_cmp);
    let cut = lats.get((lats.len() as f64 * val_share) as usize).copied().unwrap_or(f64::NEG_INFINITY);
    let gap = GPS_GAP_M / 111_000.0;
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (i, p) in photos.iter().enumerate() {
        match &p.label {
            Label::Place(name) if held.contains(name) => val.push(i),
            Label::Place(_) => train.push(i),
            Label::Gps { lat, .. } if *lat < cut => val.push(i),
            Label::Gps { lat, .. } if *lat >= cut + gap => train.push(i),
            Label::Gps { .. } => {}
        }
    }
    Split { train, val, val_places: held }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn place(name: &str) -> Photo {
        Photo { path: PathBuf::from(name), label: Label::Place(name.into()) }
    }

    #[test]
    fn gps_distances_and_labels() {
        // 0.001° of latitude is about 111 m.
        let d = distance_m((37.79, -122.40), (37.791, -122.40));
        assert!((d - 111.2).abs() < 0.5, "{d}");
        let a = Photo { path: "a".into(), label: Label::Gps { lat: 37.79, lon: -122.4 } };
        let near = Photo { path: "b".into(), label: Label::Gps { lat: 37.7903, lon: -122.4 } };
        let far = Photo { path: "c".into(), label: Label::Gps { lat: 37.80, lon: -122.4 } };
        assert!(a.may_overlap(&near) && !a.is_other_place(&near));
        assert!(!a.may_overlap(&far) && a.is_other_place(&far));
        assert!(place("x").may_overlap(&place("x")) && place("x").is_other_place(&place("y")));
        assert!(a.is_other_place(&place("x")));
    }

    #[test]
    fn split_holds_out_whole_places_and_a_gps_band_with_a_gap() {
        let mut photos: Vec<Photo> = ["a", "a", "b", "b", "c"].iter().map(|n| place(n)).collect();
        for k in 0..100 {
            photos.push(Photo { path: "g".into(), label: Label::Gps { lat: 37.78 + k as f64 * 0.0003, lon: -122.4 } });
        }
        let s = split(&photos, &["b".into()], 0.2, 1);
        assert_eq!(s.val_places, vec!["b".to_string()]);
        assert!(s.val.contains(&2) && s.val.contains(&3) && !s.train.contains(&2));
        let gps_val: Vec<usize> = s.val.iter().copied().filter(|&i| i >= 5).collect();
        assert_eq!(gps_val.len(), 20);
        for &i in &gps_val {
            for &j in s.train.iter().filter(|&&j| j >= 5) {
                let (Label::Gps { lat: a, lon: x }, Label::Gps { lat: b, lon: y }) =
                    (&photos[i].label, &photos[j].label)
                else {
                    unreachable!()
                };
                assert!(distance_m((*a, *x), (*b, *y)) >= GPS_GAP_M, "{i} and {j} are too close");
            }
        }
        let drawn = split(&photos, &[], 0.3, 7);
        assert!(!drawn.val_places.is_empty());
    }
}

// A small line/scatter chart on <canvas>: linear or log y axis, "nice" ticks, legend, dashes.
// Hand-written so the dashboard needs nothing from a CDN (the network may be closed) and no
// vendored library. Usage:
//   const chart = new Chart(canvas, {logY: true, xFormat: fmtTime, yFormat: fmtBytes});
//   chart.draw([{name: "edge-1 wire", color: "#1f77b4", points: [[x, y], ...], dash: [], mode: "line"}]);
"use strict";

const FONT = "12px system-ui, -apple-system, Segoe UI, Roboto, sans-serif";

function niceStep(span, count) {
  const raw = span / Math.max(1, count);
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const norm = raw / mag;
  return (norm < 1.5 ? 1 : norm < 3 ? 2 : norm < 7 ? 5 : 10) * mag;
}

function linearTicks(lo, hi, count) {
  if (!(hi > lo)) { hi = lo + 1; }
  const step = niceStep(hi - lo, count);
  const ticks = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) {
    ticks.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  }
  return ticks;
}

function logTicks(lo, hi) {
  const ticks = [];
  const a = Math.floor(Math.log10(lo)), b = Math.ceil(Math.log10(hi));
  const mults = b - a <= 2 ? [1, 2, 5] : [1];
  const every = Math.max(1, Math.ceil((b - a) / 6));
  for (let e = a; e <= b; e += every) {
    for (const m of mults) {
      const v = m * Math.pow(10, e);
      if (v >= lo * 0.999 && v <= hi * 1.001) ticks.push(v);
    }
  }
  return ticks;
}

class Chart {
  constructor(canvas, opts = {}) {
    this.canvas = canvas;
    this.opts = Object.assign({logY: false, xFormat: String, yFormat: String, yMin: null,
                               empty: "waiting for data"}, opts);
  }

  // Returns the number of points drawn (the page stores it in data-points for tests).
  draw(series) {
    const c = this.canvas, o = this.opts;
    const dpr = window.devicePixelRatio || 1;
    const w = c.clientWidth || 400, h = c.clientHeight || 200;
    if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
      c.width = Math.round(w * dpr); c.height = Math.round(h * dpr);
    }
    const g = c.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);
    g.font = FONT;

    const usable = series.map(s => Object.assign({}, s, {
      points: s.points.filter(p => Number.isFinite(p[0]) && Number.isFinite(p[1]) && (!o.logY || p[1] > 0)),
    })).filter(s => s.points.length > 0);
    const total = usable.reduce((n, s) => n + s.points.length, 0);

    const legendRows = this._legendLayout(g, usable, w);
    const pad = {l: 62, r: 12, t: 8 + legendRows.height, b: 24};
    const pw = w - pad.l - pad.r, ph = h - pad.t - pad.b;
    if (total === 0 || pw < 20 || ph < 20) {
      g.fillStyle = "#8a8f98"; g.textAlign = "center"; g.textBaseline = "middle";
      g.fillText(o.empty, w / 2, h / 2);
      return 0;
    }

    let xlo = Infinity, xhi = -Infinity, ylo = Infinity, yhi = -Infinity;
    for (const s of usable) for (const [x, y] of s.points) {
      if (x < xlo) xlo = x; if (x > xhi) xhi = x; if (y < ylo) ylo = y; if (y > yhi) yhi = y;
    }
    if (xhi === xlo) { xlo -= 1; xhi += 1; }
    if (o.yMin !== null && !o.logY) ylo = Math.min(ylo, o.yMin);
    let yticks;
    if (o.logY) {
      if (yhi / ylo < 10) { const mid = Math.sqrt(yhi * ylo); ylo = mid / 4; yhi = mid * 4; }
      ylo = Math.pow(10, Math.floor(Math.log10(ylo) * 4) / 4);
      yhi = Math.pow(10, Math.ceil(Math.log10(yhi) * 4) / 4);
      yticks = logTicks(ylo, yhi);
    } else {
      if (yhi === ylo) { const d = Math.abs(yhi) * 0.1 || 1; ylo -= d; yhi += d; }
      const m = (yhi - ylo) * 0.05; yhi += m; if (o.yMin === null || ylo - m >= o.yMin) ylo -= m;
      yticks = linearTicks(ylo, yhi, Math.max(2, Math.floor(ph / 40)));
      ylo = Math.min(ylo, yticks[0]); yhi = Math.max(yhi, yticks[yticks.length - 1]);
    }
    const X = x => pad.l + (x - xlo) / (xhi - xlo) * pw;
    const Y = o.logY
      ? y => pad.t + ph - (Math.log10(y) - Math.log10(ylo)) / (Math.log10(yhi) - Math.log10(ylo)) * ph
      : y => pad.t + ph - (y - ylo) / (yhi - ylo) * ph;

    // grid and axes
    g.strokeStyle = "#e3e6ea"; g.lineWidth = 1; g.fillStyle = "#5b6170";
    g.textAlign = "right"; g.textBaseline = "middle";
    for (const t of yticks) {
      const yy = Math.round(Y(t)) + 0.5;
      g.beginPath(); g.moveTo(pad.l, yy); g.lineTo(pad.l + pw, yy); g.stroke();
      g.fillText(o.yFormat(t), pad.l - 6, yy);
    }
    g.textAlign = "center"; g.textBaseline = "top";
    for (const t of linearTicks(xlo, xhi, Math.max(2, Math.floor(pw / 90)))) {
      const xx = Math.round(X(t)) + 0.5;
      g.beginPath(); g.moveTo(xx, pad.t); g.lineTo(xx, pad.t + ph); g.stroke();
      g.fillText(o.xFormat(t), xx, pad.t + ph + 5);
    }
    g.strokeStyle = "#9aa0a6";
    g.strokeRect(pad.l + 0.5, pad.t + 0.5, pw, ph);

    // data
    g.save();
    g.beginPath(); g.rect(pad.l, pad.t, pw, ph); g.clip();
    for (const s of usable) {
      const mode = s.mode || "line";
      g.strokeStyle = s.color; g.fillStyle = s.color; g.lineWidth = s.width || 1.8;
      g.setLineDash(s.dash || []);
      if (mode === "line" || mode === "both") {
        g.beginPath();
        s.points.forEach(([x, y], i) => (i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))));
        g.stroke();
      }
      g.setLineDash([]);
      if (mode === "points" || mode === "both" || s.points.length === 1) {
        const r = s.radius || 2.5;
        for (const [x, y] of s.points) { g.beginPath(); g.arc(X(x), Y(y), r, 0, 2 * Math.PI); g.fill(); }
      }
    }
    g.restore();
    this._legend(g, legendRows, pad.l);
    return total;
  }

  _legendLayout(g, series, w) {
    const rows = [[]];
    let x = 0;
    for (const s of series) {
      const width = 22 + g.measureText(s.name).width + 14;
      if (x + width > w - 70 && rows[rows.length - 1].length) { rows.push([]); x = 0; }
      rows[rows.length - 1].push({s, x});
      x += width;
    }
    return {rows, height: series.length ? rows.length * 16 : 0};
  }

  _legend(g, layout, left) {
    g.textAlign = "left"; g.textBaseline = "middle";
    layout.rows.forEach((row, i) => {
      const y = 8 + i * 16;
      for (const {s, x} of row) {
        g.strokeStyle = s.color; g.fillStyle = s.color; g.lineWidth = 2;
        if ((s.mode || "line") === "points") {
          g.beginPath(); g.arc(left + x + 9, y, 3, 0, 2 * Math.PI); g.fill();
        } else {
          g.setLineDash(s.dash || []);
          g.beginPath(); g.moveTo(left + x, y); g.lineTo(left + x + 18, y); g.stroke();
          g.setLineDash([]);
        }
        g.fillStyle = "#2b2f36";
        g.fillText(s.name, left + x + 22, y);
      }
    });
  }
}

// Formatters shared by the page.
function fmtNum(v) {
  const a = Math.abs(v);
  if (a >= 1e9) return (v / 1e9).toFixed(a >= 1e10 ? 0 : 1) + "G";
  if (a >= 1e6) return (v / 1e6).toFixed(a >= 1e7 ? 0 : 1) + "M";
  if (a >= 1e3) return (v / 1e3).toFixed(a >= 1e4 ? 0 : 1) + "k";
  if (Number.isInteger(v) || a >= 100) return v.toFixed(0);
  if (a >= 1) return v.toFixed(a >= 10 ? 1 : 2);
  return v.toPrecision(2);
}
// Decimal (SI) units, as network rates are quoted; log-axis ticks then fall on round numbers.
function fmtBytes(v) {
  const a = Math.abs(v);
  for (const [div, unit] of [[1e9, " GB"], [1e6, " MB"], [1e3, " kB"]]) {
    if (a >= div) return (v / div).toFixed(a >= 10 * div ? 0 : 1) + unit;
  }
  return v.toFixed(0) + " B";
}
function fmtTime(s) {
  s = Math.max(0, Math.round(s));
  const m = Math.floor(s / 60), r = s % 60;
  return m >= 60 ? `${Math.floor(m / 60)}h${String(m % 60).padStart(2, "0")}` : `${m}:${String(r).padStart(2, "0")}`;
}

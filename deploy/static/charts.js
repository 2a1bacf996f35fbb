// Charts on uPlot (static/vendor/uPlot.iife.min.js, MIT, vendored: no CDN, the network may be
// closed): a time or linear x axis, linear or log y, dashes, points, a shaded band (mean ± std),
// a tooltip at the cursor, drag to zoom into x (double-click: back to everything; the zoom stays
// while new data come in), click a legend entry to hide its series. Usage:
//   const chart = new Chart(div, {time: true, logY: true, yFormat: fmtBytes});
//   chart.draw([{name: "edge-1 wire", color: "#1f77b4", points: [[x, y], ...], dash: [5, 4],
//                mode: "line" | "points" | "both", width: 1.8, radius: 2.5}]);
// A series with band: true has points [[x, mean, std], ...]: the mean, and mean ± std shaded.
// Time x values are UNIX seconds. draw() returns the number of points drawn; the chart's <canvas>
// carries data-chart (from the container), data-points, data-series and data-bands (band points)
// for headless browser tests.
"use strict";

const FONT = "11px system-ui, -apple-system, Segoe UI, Roboto, sans-serif";
const CHART_HEIGHT = 190;

function fmtClock(t) {
  const d = new Date(t * 1000), p = n => String(n).padStart(2, "0");
  return `${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`;
}

// uPlot's time-axis templates with a 24-hour clock and year-month-day dates.
function fmtDate24(tpl) {
  return uPlot.fmtDate(tpl.replace(/\{M\}\/\{D\}\/\{YY\}/g, "{YYYY}-{MM}-{DD}").replace(/\{M\}\/\{D\}/g, "{MM}-{DD}")
    .replace(/\{h\}\{aa\}/g, "{HH}:00").replace(/\{h\}/g, "{HH}").replace(/\{aa\}/g, ""));
}

// The value of column `col` nearest to index i (columns of several series joined on one x have
// holes where a series has no point at that x).
function nearest(col, i, reach = 60) {
  for (let k = 0; k <= reach; k++) {
    if (i - k >= 0 && col[i - k] != null) return col[i - k];
    if (i + k < col.length && col[i + k] != null) return col[i + k];
  }
  return null;
}

function rgba(hex, alpha) {
  const n = parseInt(hex.slice(1), 16);
  return `rgba(${n >> 16 & 255},${n >> 8 & 255},${n & 255},${alpha})`;
}

class Chart {
  constructor(el, opts = {}) {
    this.el = el;
    this.opts = Object.assign({time: true, logY: false, xFormat: null, yFormat: String, yMin: null,
                               empty: "waiting for data"}, opts);
    this.plot = null;
    this.signature = null;
    this.hidden = {};           // series name -> hidden by a click on its legend entry
    this.zoomed = false;
    this.drawing = false;
    this.msg = document.createElement("div");
    this.msg.className = "chart-empty";
    this.msg.textContent = this.opts.empty;
    this.tip = document.createElement("div");
    this.tip.className = "chart-tip";
  }

  get canvas() { return this.plot ? this.plot.ctx.canvas : null; }

  xFmt(v) { return this.opts.xFormat ? this.opts.xFormat(v) : this.opts.time ? fmtClock(v) : fmtNum(v); }

  // Returns the number of points drawn (also stored in the canvas's data-points).
  draw(series) {
    const o = this.opts;
    const okY = y => Number.isFinite(y) && (!o.logY || y > 0);
    const usable = series.map(s => Object.assign({}, s, {
      points: s.points.filter(p => Number.isFinite(p[0]) && okY(p[1]) && (!s.band || Number.isFinite(p[2]))),
    })).filter(s => s.points.length > 0);
    let total = 0, bandPoints = 0;
    const tables = [], specs = [];
    for (const s of usable) {
      total += s.points.length;
      const pts = [...new Map(s.points.map(p => [p[0], p])).values()].sort((a, b) => a[0] - b[0]);
      const xs = pts.map(p => p[0]);
      if (s.band) {
        bandPoints += pts.length;
        tables.push([xs, pts.map(p => p[1]), pts.map(p => p[1] + p[2]), pts.map(p => p[1] - p[2])]);
      } else {
        tables.push([xs, pts.map(p => p[1])]);
      }
      specs.push(s);
    }
    const data = tables.length ? uPlot.join(tables) : [[], []];
    const signature = JSON.stringify(specs.map(s => [s.name, s.color, s.mode, s.dash, s.band, s.width, s.radius]));
    const width = Math.max(200, this.el.clientWidth || 400);
    if (signature !== this.signature || !this.plot) {
      this._create(specs, data, width);
      this.signature = signature;
    } else {
      if (this.plot.width !== width) this.plot.setSize({width, height: CHART_HEIGHT});
      this.drawing = true;
      if (this.zoomed) {                  // keep the user's x window; y follows the new data in it
        const {min, max} = this.plot.scales.x;
        this.plot.setData(data, false);
        this.plot.setScale("x", {min, max});
      } else {
        this.plot.setData(data);
      }
      this.drawing = false;
    }
    this.msg.style.display = total ? "none" : "";
    this.el.classList.toggle("empty", !total);
    const c = this.canvas;
    c.dataset.chart = this.el.dataset.chart || "";
    c.dataset.points = String(total);
    c.dataset.series = String(specs.length);
    c.dataset.bands = String(bandPoints);
    return total;
  }

  _series(s) {
    const mode = s.mode || "line";
    const out = {
      label: s.name, stroke: s.color, width: mode === "points" ? 0 : (s.width || 1.8), dash: s.dash || undefined,
      spanGaps: true, show: !this.hidden[s.name],
      points: {size: 2 * (s.radius || 2.5) + 1, fill: s.color, stroke: s.color, width: 0},
      value: (u, v) => v == null ? "–" : this.opts.yFormat(v),
    };
    if (mode !== "line") out.points.show = true;     // else uPlot's default: dots where they are sparse
    if (mode === "points") out.paths = () => null;
    return out;
  }

  _create(specs, data, width) {
    const o = this.opts;
    if (this.plot) this.plot.destroy();
    const series = [{label: o.time ? "time" : "x", value: (u, v) => v == null ? "–" : this.xFmt(v)}];
    const bands = [];
    this.colors = [null];
    this.edgeOf = [false];                   // series index -> a band edge (not a series of its own)
    for (const s of specs) {
      series.push(this._series(s));
      this.colors.push(s.color);
      this.edgeOf.push(false);
      if (s.band) {                          // the mean ± std edges: thin, no legend entry of their own
        const edge = {label: s.name + " ± std", stroke: rgba(s.color, 0.35), width: 1, spanGaps: true,
                      class: "band-edge", show: !this.hidden[s.name], points: {show: false},
                      value: (u, v) => v == null ? "–" : o.yFormat(v)};
        series.push(Object.assign({}, edge), Object.assign({}, edge));
        this.colors.push(s.color, s.color);
        this.edgeOf.push(true, true);
        bands.push({series: [series.length - 2, series.length - 1], fill: rgba(s.color, 0.16)});
      }
    }
    if (!specs.length) series.push({label: "", stroke: "transparent"});
    const axis = {stroke: "#5b6170", font: FONT, grid: {stroke: "#e3e6ea", width: 1},
                  ticks: {stroke: "#c8cdd3", width: 1, size: 4}};
    const yRange = (u, min, max) => {
      if (min == null || max == null) return o.logY ? [1, 10] : [0, 1];
      if (o.logY) return uPlot.rangeLog(min, max, 10, false);
      if (o.yMin !== null) min = Math.min(min, o.yMin);
      return uPlot.rangeNum(min, max, 0.1, true);
    };
    const chart = this;
    const opts = {
      width, height: CHART_HEIGHT, series, bands, fmtDate: fmtDate24,
      scales: {x: {time: o.time}, y: {distr: o.logY ? 3 : 1, range: yRange}},
      axes: [
        Object.assign({}, axis, o.time ? {} : {values: (u, vals) => vals.map(v => v == null ? "" : this.xFmt(v))}),
        Object.assign({}, axis, {size: 58, values: (u, vals) => vals.map(v => v == null ? "" : o.yFormat(v))}),
      ],
      legend: {live: false},
      cursor: {drag: {x: true, y: false}, points: {size: 7}},
      hooks: {
        setScale: [(u, key) => {
          if (key !== "x" || chart.drawing) return;
          const xs = u.data[0];
          chart.zoomed = xs.length > 1 && (u.scales.x.min > xs[0] || u.scales.x.max < xs[xs.length - 1]);
        }],
        setSeries: [(u, i) => {
          if (i == null || !u.series[i] || chart.edgeOf[i]) return;
          const show = u.series[i].show;
          chart.hidden[u.series[i].label] = !show;
          for (let k = i + 1; chart.edgeOf[k]; k++) u.setSeries(k, {show});     // a band with its mean
        }],
        setCursor: [u => chart._tooltip(u)],
      },
    };
    this.plot = new uPlot(opts, data, this.el);
    this.plot.over.appendChild(this.tip);
    this.plot.over.appendChild(this.msg);
    this.zoomed = false;
  }

  _tooltip(u) {
    const i = u.cursor.idx;
    if (i == null || !u.data[0].length) { this.tip.style.display = "none"; return; }
    const rows = [`<b>${this.xFmt(u.data[0][i])}</b>`];
    for (let s = 1; s < u.series.length; s++) {
      const ser = u.series[s];
      if (!ser.show || !ser.label || this.edgeOf[s]) continue;
      const v = nearest(u.data[s], i);
      if (v == null) continue;
      let text = this.opts.yFormat(v);
      if (this.edgeOf[s + 1]) {
        const hi = nearest(u.data[s + 1], i);
        if (hi != null) text += ` ± ${this.opts.yFormat(hi - v)}`;
      }
      rows.push(`<span style="color:${this.colors[s]}">■</span> ${ser.label}: ${text}`);
    }
    this.tip.innerHTML = rows.join("<br>");
    this.tip.style.display = "block";
    const w = u.over.clientWidth, left = u.cursor.left, top = u.cursor.top;
    this.tip.style.left = (left > w / 2 ? left - this.tip.offsetWidth - 12 : left + 12) + "px";
    this.tip.style.top = Math.max(0, top - 10) + "px";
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

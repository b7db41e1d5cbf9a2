// The kitchen, drawn: the teaching page and the experimenter's replay both call
// drawKitchen(svg, state) with a state as the gateway describes it (agent, held, objects,
// object_names, bowl, tray; started). Objects are buttons (class "object", id "object-NAME").
const NS = 'http://www.w3.org/2000/svg';
const STATIONS = ['shelf', 'table', 'oven'];
// Every station is drawn in its own coordinates (270 wide, 10 to 300 high) and placed by the
// layout: side by side on a wide screen, one above the other on a phone.
const STATION = { shelf: { x: 0, w: 270 }, table: { x: 0, w: 270 }, oven: { x: 0, w: 270 } };
// Where each station's drawing starts (its label above it).
const TOP = { shelf: 10, table: 180, oven: 125 };
function layout(svg) {
  const portrait = svg.clientWidth > 0 && svg.clientWidth < 520;
  // The ring (GO left from the shelf reaches the oven) is an arc over the stations, joining the
  // shelf's outer side to the oven's, with its sentence above it.
  if (!portrait) return { portrait, view: '0 -40 900 470',
    station: i => `translate(${20 + i * 295}, 0)`,
    sophie: i => `translate(${155 + i * 295}, 288)`,
    ring: { d: 'M 12 80 C 12 -38, 888 -38, 888 150', text: { x: 450, y: -16, rotate: 0, size: 16 },
      say: 'The kitchen is a ring: GO left from the shelf reaches the oven, GO right from the oven the shelf' } };
  // On a phone, one station above the other, each as tall as its drawing, Sophie beside hers.
  const k = 0.85, at = [];
  let y = 5;
  for (const s of STATIONS) { at.push([y, (300 - TOP[s]) * k]); y += (300 - TOP[s]) * k + 20; }
  // The ring: an arc in the free column between the stations and Sophie, from the shelf's side to
  // the oven's, its sentence along it.
  const mid = i => at[i][0] + at[i][1] / 2, top = mid(0), bottom = mid(2);
  return { portrait, view: `0 0 400 ${Math.ceil(y)}`,
    station: i => `translate(5, ${at[i][0] - TOP[STATIONS[i]] * k}) scale(${k})`,
    sophie: i => `translate(320, ${at[i][0] + Math.max(0, at[i][1] - 125) / 2}) scale(0.9)`,
    ring: { d: `M 240 ${top} C 292 ${top}, 292 ${bottom}, 240 ${bottom}`,
      text: { x: 244, y: (top + bottom) / 2, rotate: 90, size: 17 },
      say: 'a ring: left of the shelf is the oven' } };
}
const SURFACE = { shelf: 150, table: 205, oven: 150 };
const FILL = { empty: 'none', flour: '#f3ead7', eggs: '#ffd966', 'flour and eggs': '#f5dfa0', batter: '#e8c07a', 'a baked cake': '#9c5a2c' };

function el(tag, attrs, text) {
  const e = document.createElementNS(NS, tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (text !== undefined) e.textContent = text;
  return e;
}

function station(name) {
  const s = STATION[name], g = el('g', {});
  if (name === 'shelf') {
    g.append(el('rect', { x: s.x, y: 40, width: s.w, height: 250, fill: '#d9c3a1', stroke: '#7a5c36', 'stroke-width': 3, rx: 4 }));
    for (const y of [150, 280]) g.append(el('rect', { x: s.x, y, width: s.w, height: 10, fill: '#8a6a40' }));
  } else if (name === 'table') {
    g.append(el('rect', { x: s.x, y: 205, width: s.w, height: 14, fill: '#a8733f', rx: 3 }));
    for (const x of [s.x + 15, s.x + s.w - 27]) g.append(el('rect', { x, y: 219, width: 12, height: 75, fill: '#8a5a2c' }));
  } else {
    g.append(el('rect', { x: s.x, y: 150, width: s.w, height: 140, fill: '#c9ced6', stroke: '#555', 'stroke-width': 3, rx: 6 }));
    g.append(el('rect', { x: s.x + 40, y: 180, width: s.w - 80, height: 85, fill: '#3b3b3b', stroke: '#222', rx: 6 }));
    g.append(el('rect', { x: s.x + 55, y: 195, width: s.w - 110, height: 55, fill: '#ffb347', opacity: .35 }));
    g.append(el('rect', { x: s.x + 10, y: 160, width: 20, height: 8, fill: '#333' }));
  }
  g.append(el('text', { x: s.x + s.w / 2, y: TOP[name] + 20, 'text-anchor': 'middle', 'font-size': 20, fill: '#333' }, name.toUpperCase()));
  return g;
}

// One object's drawing, its base at (x, y).
function drawObject(state, name, x, y) {
  const g = el('g', {});
  if (name === 'flour') {
    g.append(el('path', { d: `M${x - 22} ${y} L${x - 18} ${y - 50} Q${x} ${y - 62} ${x + 18} ${y - 50} L${x + 22} ${y} Z`, fill: '#f7f1e3', stroke: '#8c7b5a', 'stroke-width': 2 }));
    g.append(el('text', { x, y: y - 18, 'text-anchor': 'middle', 'font-size': 12, fill: '#6b5a3a' }, 'FLOUR'));
  } else if (name === 'eggs') {
    g.append(el('rect', { x: x - 28, y: y - 14, width: 56, height: 14, fill: '#c7b299', stroke: '#7d6a50' }));
    for (const dx of [-16, 0, 16]) g.append(el('ellipse', { cx: x + dx, cy: y - 22, rx: 8, ry: 11, fill: '#fffdf5', stroke: '#9b8b70' }));
  } else if (name === 'bowl') {
    const fill = FILL[state.bowl] || 'none';
    if (fill !== 'none') g.append(el('ellipse', { cx: x, cy: y - 34, rx: 30, ry: 7, fill }));
    g.append(el('path', { d: `M${x - 34} ${y - 34} Q${x} ${y + 12} ${x + 34} ${y - 34}`, fill: 'none', stroke: '#3d6fa8', 'stroke-width': 5 }));
  } else if (name === 'spoon') {
    g.append(el('line', { x1: x - 24, y1: y - 4, x2: x + 14, y2: y - 34, stroke: '#777', 'stroke-width': 5, 'stroke-linecap': 'round' }));
    g.append(el('ellipse', { cx: x + 20, cy: y - 39, rx: 10, ry: 6, fill: '#aaa', transform: `rotate(-38 ${x + 20} ${y - 39})` }));
  } else if (name === 'tray') {
    const fill = FILL[state.tray] || 'none';
    if (fill !== 'none') g.append(el('rect', { x: x - 26, y: y - 18, width: 52, height: 12, rx: state.tray === 'a baked cake' ? 6 : 2, fill }));
    g.append(el('rect', { x: x - 34, y: y - 7, width: 68, height: 7, fill: '#666', rx: 2 }));
  }
  return g;
}

// Sophie, the top of her antenna at (0, 0), and what she holds.
function sophie(held) {
  const g = el('g', { id: 'sophie', 'aria-hidden': 'true' });
  g.append(el('circle', { cx: 0, cy: 0, r: 4, fill: '#e66100' }));
  g.append(el('line', { x1: 0, y1: 2, x2: 0, y2: 12, stroke: '#a67c00', 'stroke-width': 2 }));
  g.append(el('circle', { cx: 0, cy: 34, r: 22, fill: '#ffe3a8', stroke: '#a67c00', 'stroke-width': 2 }));
  for (const dx of [-8, 8]) g.append(el('circle', { cx: dx, cy: 30, r: 3.5, fill: '#333' }));
  g.append(el('rect', { x: -26, y: 57, width: 52, height: 50, rx: 10, fill: '#ffd27f', stroke: '#a67c00', 'stroke-width': 2 }));
  g.append(el('line', { x1: 26, y1: 72, x2: 52, y2: 64, stroke: '#a67c00', 'stroke-width': 5, 'stroke-linecap': 'round' }));
  g.append(el('text', { x: 0, y: 126, 'text-anchor': 'middle', 'font-size': 16, fill: '#333' }, 'Sophie'));
  return g;
}

// `label` is the size of the object's name, in the drawing's units: larger where the drawing is
// shown smaller (a phone, Sophie's hand), so that it reads at 12 px or more on the screen.
function object(state, name, i, x, y, at, label) {
  const contents = name === 'bowl' ? ' with ' + state.bowl : name === 'tray' ? ' with ' + state.tray : '';
  const place = at === 'held' ? "in Sophie's hand" : 'on the ' + at;
  const g = el('g', { class: 'object', 'data-object': i, id: 'object-' + name, role: 'button', tabindex: 0,
    'aria-label': `${name}${contents}, ${place}. Press to point Sophie at the ${name} (key ${i + 1}).` });
  g.append(el('rect', { class: 'hit', x: x - 40, y: y - 64, width: 80, height: 70, fill: 'transparent', stroke: 'none', rx: 6 }));
  g.append(drawObject(state, name, x, y));
  // Below the object and clear of the plank it stands on (planks are 10 high).
  g.append(el('text', { x, y: y + 12 + label, 'text-anchor': 'middle', 'font-size': label, fill: '#333' }, `${i + 1} ${name}`));
  return g;
}

// The ring the stations make, as `L.ring` places it (arrowheads at both ends).
function ring(L) {
  const g = el('g', { id: 'ring', 'aria-label': L.ring.say, role: 'img' });
  const defs = el('defs', {});
  const head = el('marker', { id: 'ring-head', viewBox: '0 0 10 10', refX: 8, refY: 5, markerWidth: 7, markerHeight: 7, orient: 'auto-start-reverse' });
  head.append(el('path', { d: 'M 0 0 L 10 5 L 0 10 z', fill: '#666' }));
  defs.append(head);
  g.append(defs);
  g.append(el('path', { d: L.ring.d, fill: 'none', stroke: '#666', 'stroke-width': 2, 'stroke-dasharray': '6 5', 'marker-start': 'url(#ring-head)', 'marker-end': 'url(#ring-head)' }));
  const t = L.ring.text;
  g.append(el('text', { x: t.x, y: t.y, 'text-anchor': 'middle', 'font-size': t.size, fill: '#444', transform: `rotate(${t.rotate} ${t.x} ${t.y})` }, L.ring.say));
  return g;
}

function drawKitchen(svg, state) {
  const L = layout(svg);
  svg.setAttribute('viewBox', L.view);
  svg.replaceChildren();
  svg.append(ring(L));
  const groups = {};
  STATIONS.forEach((s, i) => {
    groups[s] = station(s);
    groups[s].setAttribute('transform', L.station(i));
    svg.append(groups[s]);
  });
  if (!state || !state.started) {
    svg.append(el('text', { x: L.portrait ? 200 : 450, y: L.portrait ? 820 : 400, 'text-anchor': 'middle', 'font-size': 20 }, 'Waiting for Sophie to start…'));
    return;
  }
  const me = sophie(state.held);
  me.setAttribute('transform', L.sophie(STATIONS.indexOf(state.agent)));
  const slot = { shelf: 0, table: 0, oven: 0 };
  // The drawing's scale on screen: a phone shows it at about three quarters (and its stations at
  // 0.85), a desktop at about one.
  const label = L.portrait ? 20 : 15;
  state.object_names.forEach((name, i) => {
    const at = state.objects[name];
    if (at === 'held') {
      const hand = el('g', { transform: 'translate(60, 70) scale(0.7)' });
      hand.append(object(state, name, i, 0, 40, at, Math.round(label / 0.7)));
      me.append(hand);
      return;
    }
    // Three to a row: the shelf's second plank, or a row behind on the table and the oven.
    const k = slot[at]++;
    const x = 45 + (k % 3) * 90 + (k >= 3 && at !== 'shelf' ? 45 : 0);
    const y = SURFACE[at] + (k >= 3 ? (at === 'shelf' ? 130 : -72) : 0);
    groups[at].append(object(state, name, i, x, y, at, label));
  });
  svg.append(me);
}


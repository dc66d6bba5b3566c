// The front page: upload a folder of photos to POST /jobs, follow GET /jobs/{id}, link the results.
'use strict';
(function () {
  const $ = (id) => document.getElementById(id);
  const IMAGE = /\.(png|jpe?g|tiff?|exr|bmp|webp)$/i;
  const CAMERAS = ['transforms.json', 'transforms_train.json'];
  window.frontSeen = [];

  const stem = (name) => name.split('/').pop().replace(/\.[^.]*$/, '');
  const fail = (msg) => { $('error').textContent = msg; $('submit').disabled = false; };
  const headers = () => ($('token').value ? { Authorization: 'Bearer ' + $('token').value } : {});
  const withToken = (url) => ($('token').value
    ? url + (url.includes('?') ? '&' : '?') + 'token=' + encodeURIComponent($('token').value) : url);

  $('photos').addEventListener('change', () => {
    const files = [...$('photos').files];
    const images = files.filter((f) => IMAGE.test(f.name)).length;
    $('picked').textContent = `${files.length} files, ${images} images`;
  });

  // The photos to send: the images the cameras file names (a nerf_synthetic folder also holds
  // held-out test images), else every image of the folder.
  async function choose() {
    const files = [...$('photos').files];
    let cameras = $('cameras').files[0] || null;
    if (!cameras) {
      for (const name of CAMERAS) {
        cameras = files.find((f) => f.name === name && (f.webkitRelativePath || name).split('/').length <= 2) || null;
        if (cameras) break;
      }
    }
    let images = files.filter((f) => IMAGE.test(f.name) && !f.name.startsWith('.'));
    if (cameras && cameras.name.endsWith('.json')) {
      try {
        const meta = JSON.parse(await cameras.text());
        const paths = (meta.frames || []).map((fr) => String(fr.file_path || ''));
        // by path inside the folder first (train/r_0 and test/r_0 differ), else by name alone
        const noExt = (p) => p.replace(/^\.\//, '').replace(/\.[^./]*$/, '');
        const rel = (f) => noExt((f.webkitRelativePath || f.name).split('/').slice(1).join('/') || f.name);
        const byPath = new Set(paths.map(noExt));
        const matched = images.filter((f) => byPath.has(rel(f)));
        const byName = new Set(paths.map(stem));
        if (matched.length) images = matched;
        else if (byName.size) images = images.filter((f) => byName.has(stem(f.name)));
      } catch (e) { throw new Error(`${cameras.name}: not JSON (${e.message})`); }
    }
    return { images, cameras };
  }

  function showStages(job) {
    const ul = $('stages');
    ul.textContent = '';
    for (const s of job.stages) {
      const li = document.createElement('li');
      li.className = s.state;
      let text = `${s.name}: ${s.state}`;
      if (s.state === 'running') text += ` ${Math.round(100 * s.progress)}%`;
      if (s.views_total) text += ` (views ${s.views_done}/${s.views_total})`;
      if (s.skipped && s.reason) text += ` (${s.reason})`;
      if (s.seconds !== null && s.seconds !== undefined && s.state !== 'running') text += ` in ${s.seconds.toFixed(1)} s`;
      li.textContent = text;
      ul.appendChild(li);
    }
    $('progress').value = job.progress;
    const last = window.frontSeen[window.frontSeen.length - 1];
    const now = `${job.state}:${job.stage || ''}`;
    if (last !== now) window.frontSeen.push(now);
  }

  function link(id, text, href, download) {
    const a = document.createElement('a');
    a.id = id; a.textContent = text; a.href = href;
    if (download) {
      a.setAttribute('download', '');
      if ($('token').value) {   // a plain link cannot send the bearer header
        a.addEventListener('click', async (e) => {
          e.preventDefault();
          const r = await fetch(href, { headers: headers() });
          if (!r.ok) { fail(`${text}: HTTP ${r.status}`); return; }
          const url = URL.createObjectURL(await r.blob());
          const tmp = document.createElement('a'); tmp.href = url; tmp.download = download; tmp.click();
          setTimeout(() => URL.revokeObjectURL(url), 10000);
        });
      }
    }
    $('links').appendChild(a);
  }

  async function poll(id) {
    for (;;) {
      const r = await fetch(`/jobs/${id}`, { headers: headers() });
      const job = await r.json();
      if (!r.ok) { fail(job.error ? `${job.error.code}: ${job.error.message}` : `HTTP ${r.status}`); return; }
      showStages(job);
      if (job.state === 'succeeded') {
        link('viewer-link', 'Open the viewer', withToken(`/jobs/${id}/viewer`));
        link('bundle-link', 'Bundle (zip)', `/jobs/${id}/bundle`, `tree-${id}.zip`);
        link('glb-link', 'glTF (.glb)', withToken(`/jobs/${id}/glb`));
        // the coarser levels of detail, one file each for an engine's LOD group (docs/viewer.md)
        const pack = job.stages.find((s) => s.name === 'pack');
        for (let k = 1; k < ((pack && pack.info && pack.info.lod_levels) || 1); k++) {
          link(`glb-lod${k}-link`, `glTF, level of detail ${k}`, withToken(`/jobs/${id}/glb?lod=${k}`));
        }
        link('preview-link', 'Preview (PNG)', `/jobs/${id}/preview`, `tree-${id}.png`);
        $('submit').disabled = false;
        return;
      }
      if (job.state === 'failed' || job.state === 'cancelled') {
        fail(`job ${job.state}` + (job.error ? `: ${job.error.code}: ${job.error.message}` : ''));
        return;
      }
      await new Promise((res) => setTimeout(res, 500));
    }
  }

  $('upload').addEventListener('submit', async (e) => {
    e.preventDefault();
    $('error').textContent = '';
    $('links').textContent = '';
    $('submit').disabled = true;
    try {
      const { images, cameras } = await choose();
      if (!images.length) { fail('the folder holds no photos (PNG, JPEG, TIFF, EXR, BMP, WebP)'); return; }
      const form = new FormData();
      for (const f of images) form.append('photos', f, f.name);
      if (cameras) form.append('cameras', cameras, cameras.name);
      if ($('params').value.trim()) form.append('params', $('params').value.trim());
      const r = await fetch('/jobs', { method: 'POST', body: form, headers: headers() });
      const body = await r.json();
      if (r.status !== 202) { fail(body.error ? `${body.error.code}: ${body.error.message}` : `HTTP ${r.status}`); return; }
      $('job').hidden = false;
      $('job-title').textContent = `Job ${body.id} (${images.length} photos${cameras ? ', cameras ' + cameras.name : ''})`;
      showStages(body);
      await poll(body.id);
    } catch (err) { fail(String(err && err.message || err)); }
  });
})();

// The session view's images: the newest keyframe's colour and its uncertainty maps as heat maps.

import { MapEncoding, type PixelMap } from "./gen/scout/v1/scout_pb";
import { finiteRange, heatmap } from "./colormap";
import { png8ToU, f16le } from "./pixels";
import { $, drawColorBar, putValues } from "./ui";

let keyframeColorUrl: string | undefined;
export function drawKeyframeColor(png: Uint8Array | undefined): void {
  $("keyframe-color-figure").classList.toggle("empty", !png);
  if (!png) {
    return;
  }
  if (keyframeColorUrl) {
    URL.revokeObjectURL(keyframeColorUrl);
  }
  keyframeColorUrl = URL.createObjectURL(new Blob([png as BlobPart], { type: "image/png" }));
  ($("keyframe-color") as HTMLImageElement).src = keyframeColorUrl;
}

async function pixelMapValues(map: PixelMap): Promise<Float32Array> {
  if (map.encoding === MapEncoding.F16) {
    return f16le(map.data);
  }
  const bitmap = await createImageBitmap(new Blob([map.data as BlobPart], { type: "image/png" }));
  const canvas = new OffscreenCanvas(bitmap.width, bitmap.height);
  const context = canvas.getContext("2d") as OffscreenCanvasRenderingContext2D;
  context.drawImage(bitmap, 0, 0);
  const rgba = context.getImageData(0, 0, bitmap.width, bitmap.height).data;
  const values = new Float32Array(bitmap.width * bitmap.height);
  for (let i = 0; i < values.length; i++) {
    values[i] = png8ToU(rgba[4 * i]);
  }
  return values;
}

export async function drawPixelMap(id: string, map: PixelMap | undefined): Promise<void> {
  const figure = $(id + "-figure");
  figure.classList.toggle("empty", !map);
  if (!map) {
    return;
  }
  const values = await pixelMapValues(map);
  const [lo, hi] = finiteRange(values);
  putValues($(id), map.width, map.height, heatmap(values, lo, hi));
  drawColorBar($(id + "-bar"));
  $(id + "-range").textContent = `${lo.toFixed(2)} – ${hi.toFixed(2)}`;
}

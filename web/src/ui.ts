// What every part of the page shares: element lookup, messages, canvas helpers.

import { ConnectError, Code } from "@connectrpc/connect";
import { heatmap } from "./colormap";

export const $ = <T extends HTMLElement>(id: string) => document.getElementById(id) as T;

export function describeError(error: unknown): string {
  if (error instanceof ConnectError) {
    switch (error.code) {
      case Code.Unauthenticated:
        return `The server wants a token: enter it above. (${error.rawMessage})`;
      case Code.PermissionDenied:
        return `The token is not allowed to do this. (${error.rawMessage})`;
      case Code.Unavailable:
        return `The server is not reachable; retrying. (${error.rawMessage})`;
      default:
        return `${Code[error.code]}: ${error.rawMessage}`;
    }
  }
  return error instanceof Error ? error.message : String(error);
}

export function showError(text: string | undefined): void {
  const banner = $("error");
  banner.textContent = text ?? "";
  banner.hidden = !text;
}

export function setStatus(id: string, text: string): void {
  $(id).textContent = text;
}

export function putValues(canvas: HTMLCanvasElement, width: number, height: number, rgba: Uint8ClampedArray): void {
  canvas.width = width;
  canvas.height = height;
  const context = canvas.getContext("2d") as CanvasRenderingContext2D;
  context.putImageData(new ImageData(rgba as Uint8ClampedArray<ArrayBuffer>, width, height), 0, 0);
}

export function drawColorBar(canvas: HTMLCanvasElement): void {
  canvas.width = 128;
  canvas.height = 1;
  const values = Array.from({ length: 128 }, (_, i) => i / 127);
  putValues(canvas, 128, 1, heatmap(values, 0, 1));
}

export function prepare(canvas: HTMLCanvasElement): CanvasRenderingContext2D {
  const rect = canvas.getBoundingClientRect();
  canvas.width = Math.max(120, Math.round(rect.width));
  canvas.height = Math.max(120, Math.round(rect.height));
  const context = canvas.getContext("2d") as CanvasRenderingContext2D;
  context.fillStyle = "#10151c";
  context.fillRect(0, 0, canvas.width, canvas.height);
  return context;
}

export function label(context: CanvasRenderingContext2D, text: string): void {
  context.fillStyle = "#9aa7b4";
  context.font = "12px system-ui, sans-serif";
  context.fillText(text, 8, 16);
}

function u = rand(varargin)
%RAND Deterministic stand-in for rand, used only around SIHR's Akashi2016 (run_sihr.m).
%  u_k = frac(k * 0.6180339887498949), k = 1, 2, ... continuing across calls (a Weyl sequence);
%  rand('reset') restarts at k = 1. Arrays are filled in column-major order, as rand fills them.
%  Python rebuilds the same numbers (tests/recon/test_highlight_methods.py, weyl_uniform).
persistent k
if isempty(k)
    k = 0;
end
if nargin == 1 && ischar(varargin{1}) && strcmp(varargin{1}, 'reset')
    k = 0;
    u = [];
    return
end
dims = [];
for i = 1:nargin
    if isnumeric(varargin{i})
        dims = [dims, varargin{i}(:)'];
    end
end
if isscalar(dims)
    dims = [dims, dims];
end
n = prod(dims);
idx = k + (1:n)';
phi = 0.6180339887498949;
x = idx * phi;
u = reshape(x - floor(x), dims);
k = k + n;
end

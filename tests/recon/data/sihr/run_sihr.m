% Reference outputs of the SIHR toolbox for tests/recon/test_highlight_methods.py.
%
%   cd tests/recon/data/sihr
%   octave --no-gui --quiet run_sihr.m /work/shared/reference/SIHR
%
% Reads inputs/*.png (16-bit linear RGB, value / 65535 in [0, 1]) and writes, for each input NAME and
% method M, outputs/NAME_M.png: SIHR's diffuse estimate, clipped to [0, 1], as 16-bit PNG
% (round(65535 * value)). Methods: Yang2010, Shen2013, Shen2009, Shen2008, Akashi2016 (its rand
% replaced by weyl/rand.m, a deterministic sequence the tests rebuild), Yamamoto2019 over Shen2013,
% and 'shen2013fixed' / 'yamamoto2019fixed': the same with Shen2013.m line 158 corrected (the
% nearest-mean reassignment starts from cluster 1's mean, not cluster 2's); Tan2005 (its waitbar
% replaced by a stand-in that draws nothing: there is no display), Yoon2006, and 'yoon2006fixed':
% Yoon2006 with Yoon2006.m line 58 corrected (the pairs skipped at the ends of the columns, the order
% in which it reads the pixels, not at the ends of the rows).
args = argv();
sihr = args{1};
here = pwd();
run(fullfile(sihr, 'SIHR.m'));
pkg load image

% the patched Shen2013 (function Shen2013fixed) in a temporary folder
fixdir = tempname();
mkdir(fixdir);
src = fileread(fullfile(sihr, 'Shen2013', 'Shen2013.m'));
bad = 'dist_min = abs(c(1)-clust_mean(2, 1)) + abs(c(2)-clust_mean(2, 2));';
good = 'dist_min = abs(c(1)-clust_mean(1, 1)) + abs(c(2)-clust_mean(1, 2));';
assert(numel(strfind(src, bad)) == 1, 'Shen2013.m line 158 not as expected');
src = strrep(src, bad, good);
src = strrep(src, 'function I_d = Shen2013(I)', 'function I_d = Shen2013fixed(I)');
fid = fopen(fullfile(fixdir, 'Shen2013fixed.m'), 'w');
fputs(fid, src);
fclose(fid);

% the patched Yoon2006 (function Yoon2006fixed)
src = fileread(fullfile(sihr, 'Yoon2006', 'Yoon2006.m'));
bad = 'skip((1:n_row-1)*n_col) = true;';
good = 'skip((1:n_col-1)*n_row) = true;';
assert(numel(strfind(src, bad)) == 1, 'Yoon2006.m line 58 not as expected');
src = strrep(src, bad, good);
src = strrep(src, 'function I_d = Yoon2006(I)', 'function I_d = Yoon2006fixed(I)');
fid = fopen(fullfile(fixdir, 'Yoon2006fixed.m'), 'w');
fputs(fid, src);
fclose(fid);

% Tan2005's progress bar, without a display
fid = fopen(fullfile(fixdir, 'waitbar.m'), 'w');
fputs(fid, "function h = waitbar(varargin)\nif nargout > 0\n    h = [];\nend\nend\n");
fclose(fid);
addpath(fixdir);

mkdir('outputs');
names = {'tooth_a', 'tooth_b', 'chromatic'};
log = fopen(fullfile('outputs', 'run_sihr.log'), 'w');
fprintf(log, '%s\nimage package %s\n', version(), pkg('list', 'image'){1}.version);
for i = 1:numel(names)
    I = double(imread(fullfile('inputs', [names{i}, '.png']))) / 65535;
    methods = {'yang2010', @() Yang2010(I); ...
               'shen2013', @() Shen2013(I); ...
               'shen2013fixed', @() Shen2013fixed(I); ...
               'shen2009', @() Shen2009(I); ...
               'shen2008', @() Shen2008(I); ...
               'akashi2016', []; ...
               'yamamoto2019', @() Yamamoto2019(I, @Shen2013); ...
               'yamamoto2019fixed', @() Yamamoto2019(I, @Shen2013fixed); ...
               'tan2005', @() Tan2005(I); ...
               'yoon2006', @() Yoon2006(I); ...
               'yoon2006fixed', @() Yoon2006fixed(I)};
    for m = 1:rows(methods)
        tic;
        if strcmp(methods{m, 1}, 'akashi2016')
            addpath(fullfile(here, 'weyl'));
            rand('reset');
            I_d = Akashi2016(I);
            rmpath(fullfile(here, 'weyl'));
        else
            I_d = methods{m, 2}();
        end
        t = toc;
        fprintf(log, '%s %s %.3f s, range [%.4f, %.4f]\n', names{i}, methods{m, 1}, t, min(I_d(:)), max(I_d(:)));
        imwrite(uint16(round(65535 * min(1, max(0, I_d)))), ...
                fullfile('outputs', [names{i}, '_', methods{m, 1}, '.png']));
    end
end
fclose(log);
rmpath(fixdir);
